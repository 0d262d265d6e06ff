"""The test suite: one folder per package (stitcher, onebev_model, cli) plus bench; shared builders in support.py."""
