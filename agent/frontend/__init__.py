"""The monocular image front-end: pixels in, the estimator's CameraFrame out.

``Tracker`` (tracker.py) turns one camera's (H, W) uint8 images into
zenvio.sensors.CameraFrames (stable int64 track ids, distorted pixels, 256-bit ORB
descriptors); ``FrontendOptions`` (options.py) holds its settings and the measurements
behind the defaults; ``track_source`` (source_tracks.py) runs a Tracker over an image
source and reports tracks, survival and time per frame. Monocular only: stereo is out of
scope (a second camera would be a second Tracker, with no cross-camera tracks).
"""
from zenvio.agent.frontend.options import FrontendOptions
from zenvio.agent.frontend.source_tracks import track_source
from zenvio.agent.frontend.tracker import FrameStats, Tracker

__all__ = ["FrameStats", "FrontendOptions", "Tracker", "track_source"]
