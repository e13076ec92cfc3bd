"""From a capture to a posed scene: photos or a video through structure from motion (pycolmap).

``process`` is the whole path; ``photos`` (upright, size-bounded copies, alpha as masks),
``video`` (sharpest frame per time bin) and ``sfm`` (extraction, matching, mapping,
undistortion) are its stages.
"""

from .process import ProcessResult, is_capture, process
from .sfm import SfMOptions, SfMStats

__all__ = ["process", "is_capture", "ProcessResult", "SfMOptions", "SfMStats"]
