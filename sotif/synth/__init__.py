"""The synthetic SOTIF world (renderer, labels) and the built-in ensemble recipe.

For a closed loop::

    from sotif.synth import Actor, Backdrop, Camera, EgoPose, Road, Trigger, render_frame

    camera, road = Camera().scaled(640, 384), Road()
    backdrop = Backdrop.random(np.random.default_rng(0), road, -20.0, 400.0)   # once per scenario
    image, labels = render_frame(camera, EgoPose(x, y, yaw), actors, [Trigger("rain", 0.6)],
                                 seed=frame_index, backdrop=backdrop, road=road)
    ranges, laterals = camera.box_ground_position(boxes)                      # monocular ranging

Nothing here imports torch; only :mod:`sotif.training.builtin_recipe` and :mod:`sotif.training.tiny_detector` do.
"""

from sotif.synth.camera import Camera, camera_for_fov
from sotif.synth.labels import ObjectLabel
from sotif.synth.render import Backdrop, render_frame
from sotif.synth.triggers import TRIGGERS, Trigger
from sotif.synth.world import POSTURES, Actor, EgoPose, Road

__all__ = ["Actor", "Backdrop", "Camera", "EgoPose", "ObjectLabel", "POSTURES", "Road", "TRIGGERS", "Trigger",
           "camera_for_fov", "render_frame"]
