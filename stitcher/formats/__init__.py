"""The on-disk contract between the builder and the model: HDF5 shards and manifest, image codecs, atomic
writes, safe input readers. ``onebev_model`` imports only this package (and ``stitcher.errors``)."""
