"""``onebev-synth``: a procedural world written in the real nuScenes and DeepAccident on-disk formats.

``make_nuscenes`` and ``make_deepaccident`` write whole datasets; ``make_district`` (a nuScenes scene's own
road layout), ``make_world`` (the template town of the DeepAccident scenarios), ``Scene`` and the render
functions are reusable (e.g. to judge a stitcher against the ideal panorama).
"""

from stitcher.synth.deepaccident import make_deepaccident
from stitcher.synth.nuscenes import make_nuscenes
from stitcher.synth.render import Scene, cast_rays, render_camera, render_panorama, render_rays
from stitcher.synth.world import World, make_district, make_world

__all__ = ["make_nuscenes", "make_deepaccident", "make_district", "make_world", "World", "Scene", "render_camera",
           "render_rays", "cast_rays", "render_panorama"]
