"""``qftsynth shape``: interactive loop shaping on the Nichols chart, served as a
local web app (CONTRACT §9, docs/shape.md).

The layer above io/: a session (:mod:`.session`) holds the problem, its bounds
and the design's history; :mod:`.elements` maps the controller's elements to
zero-pole-gain form; :mod:`.jobs` runs the check and the synthesizer off the
request path; :mod:`.server` answers HTTP; :mod:`.app` is the command.
"""

from .app import run_shape
from .elements import elements_to_zpk, zpk_to_elements
from .session import ShapeSession

__all__ = ["run_shape", "ShapeSession", "elements_to_zpk", "zpk_to_elements"]
