"""The stage sections of the report, whose figures are drawn with matplotlib.

Kept apart from :mod:`pipeline.qa.report` so that the process that assembles the page need not
import matplotlib when the sections are drawn in worker processes: those import this module
ahead (``stages/render_report.py``'s ``WORKER_MODULES``, :mod:`pipeline.engine.warm`).
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.qa.report.blocks import Section
from pipeline.qa.report.dem import section_dem
from pipeline.qa.report.detection import section_detection
from pipeline.qa.report.inputs import Ctx
from pipeline.qa.report.lazma import section_lazma
from pipeline.qa.report.orientation import section_orientation
from pipeline.qa.report.registration import section_registration
from pipeline.qa.report.targets import section_targets

#: The stage sections, in no particular order: the page orders them by the pipeline's
#: execution order of the first stage each shows (``pipeline.qa.report.SECTION_NAMES``: their names).
BUILDERS: list[Callable[[Ctx], Section]] = [section_detection, section_orientation, section_registration,
                                             section_dem, section_targets, section_lazma]
