"""Deprecated alias of :mod:`onebev_model.scan` (the public selective-scan API), kept for one release."""

import warnings

from onebev_model.scan import default_chunk_size, scan_backend, selective_scan_fn, selective_scan_reference

__all__ = ["selective_scan_fn", "selective_scan_reference", "scan_backend", "default_chunk_size"]

warnings.warn("onebev_model.selective_scan is deprecated; import from onebev_model.scan", DeprecationWarning,
              stacklevel=2)
