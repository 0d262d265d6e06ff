"""``torch.load`` of foreign training files with an unpickler that never imports or calls their code.

A torch checkpoint is a pickle: ``torch.load(weights_only=False)`` imports and calls whatever globals the
file names, and ``weights_only=True`` refuses the mmengine / numpy objects a training framework stores
beside the weights. Here every global is decided by name when the unpickler meets it, before anything
that uses it runs:

- tensor rebuilding and plain containers resolve to the real functions (data only);
- globals of the packages named in ``inert_packages`` (e.g. ``mmengine``) become :class:`InertObject`
  stand-ins that accept any arguments, items and state and do nothing, so the rest of the file reads;
- any other global (``os.system``, ``builtins.eval``, ...) is refused: :class:`ForbiddenGlobal`; or, with
  ``inert_packages=None``, becomes a stand-in too (nothing runs either way; refusing says so loudly).
"""

from __future__ import annotations

import _compat_pickle
import codecs
import pickle
import types
from collections import OrderedDict
from collections.abc import Collection
from os import PathLike
from typing import Any

import torch

# What a state dict and an optimizer state need (torch resolves storage classes itself before asking).
_TRUSTED_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): OrderedDict,
    ("torch", "Size"): torch.Size,
    ("torch", "device"): torch.device,
    ("torch.nn.parameter", "Parameter"): torch.nn.Parameter,
    ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): torch._utils._rebuild_parameter_with_state,
    ("_codecs", "encode"): codecs.encode,  # how protocol 2 stores bytes
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
}


class ForbiddenGlobal(pickle.UnpicklingError):
    """The file names a global that is neither data nor from an inert package; nothing of it was imported."""

    def __init__(self, qualified: str):
        super().__init__(f"refers to {qualified}, which is not allowed (it could run code)")
        self.qualified = qualified


class InertObject(dict):
    """What a global of an inert package becomes: takes arguments, items, list items and state, keeps nothing.

    A dict so that pickled dict subclasses (mmengine's ``ConfigDict``) still take their items; calling an
    instance returns another stand-in, for reduce chains such as ``getattr(cls, name)(...)``.
    """

    def __init__(self, *args: object, **kwargs: object):
        super().__init__()

    def __call__(self, *args: object, **kwargs: object) -> InertObject:
        return InertObject()

    def __setstate__(self, state: object) -> None:
        """Ignore the pickled attributes."""

    def append(self, item: object) -> None:
        """Ignore list items (pickled list subclasses)."""

    def extend(self, items: object) -> None:
        """Ignore list items (pickled list subclasses)."""


def _unpickler_module(inert_packages: frozenset[str] | None, stand_ins: set[str]) -> types.SimpleNamespace:
    """The ``pickle_module`` torch.load expects (an Unpickler class and load()), recording stand-ins by name."""

    class RestrictedUnpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            # Protocol 0-2 files carry Python 2 names (__builtin__, copy_reg): map them as pickle does.
            if (module, name) in _compat_pickle.NAME_MAPPING:
                module, name = _compat_pickle.NAME_MAPPING[(module, name)]
            elif module in _compat_pickle.IMPORT_MAPPING:
                module = _compat_pickle.IMPORT_MAPPING[module]
            trusted = _TRUSTED_GLOBALS.get((module, name))
            if trusted is not None:
                return trusted
            if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
                return getattr(torch, name)
            if inert_packages is None or module.split(".")[0] in inert_packages:
                stand_ins.add(f"{module}.{name}")
                return InertObject
            raise ForbiddenGlobal(f"{module}.{name}")

    return types.SimpleNamespace(Unpickler=RestrictedUnpickler,
                                 load=lambda file, **kwargs: RestrictedUnpickler(file, **kwargs).load(),
                                 __name__="onebev_model.safe_torch_load.restricted")


def restricted_torch_load(path: str | PathLike[str], inert_packages: Collection[str] | None
                          ) -> tuple[Any, tuple[str, ...]]:
    """Unpickle a torch file on the CPU; returns (content, sorted names of the globals made inert).

    ``inert_packages``: top-level package names whose globals become stand-ins; None: every global
    outside the data allow-list does.

    Raises:
        ForbiddenGlobal: the file names a global outside the data allow-list and ``inert_packages``.
        OSError, RuntimeError, pickle.UnpicklingError, ...: the file is missing or not a torch file.
    """
    stand_ins: set[str] = set()
    content = torch.load(path, map_location="cpu", weights_only=False,
                         pickle_module=_unpickler_module(None if inert_packages is None else frozenset(inert_packages),
                                                         stand_ins))
    return content, tuple(sorted(stand_ins))
