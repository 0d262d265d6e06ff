"""``onebev-synth``: a procedural world written in the real nuScenes and DeepAccident on-disk formats.

``nuscenes.make_nuscenes`` and ``deepaccident.make_deepaccident`` write whole datasets; ``world.make_district``
(a nuScenes scene's own road layout), ``world.make_world`` (the template town of the DeepAccident scenarios),
``render.Scene`` and the render functions are reusable (e.g. to judge a stitcher against the ideal panorama).
``procedural_shards`` writes shards directly, without a dataset, for the GPU check. The package imports none of
its modules itself, so ``procedural_shards`` loads neither the world nor the camera model (the GPU machine has no
pyquaternion).
"""
