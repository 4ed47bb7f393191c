"""The stage sections of the report (their figures: :mod:`pipeline.qa.report.plots`, matplotlib).

Imported by :func:`pipeline.qa.report.builders` when the page is drawn.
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
