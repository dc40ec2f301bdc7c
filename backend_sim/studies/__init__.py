"""The seed's simulation studies, made executable: `bronchoconsole experiment NAME --out DIR`.

Each study module has `run(quick: bool = False) -> Result`: tables (written as CSV), figures
(plot specs the CLI renders to PNG through `ui.figures`) and a Markdown summary with the numbers.
`quick` shrinks sample counts for tests; the published numbers come from full runs.
"""

from __future__ import annotations

import importlib

from console.report import Result

STUDIES = {
    "energy": "backend_sim.studies.energy",
    "force-map": "backend_sim.studies.force_map",
    "workspace": "backend_sim.studies.workspace",
}


def run_study(name: str, quick: bool = False) -> Result:
    return importlib.import_module(STUDIES[name]).run(quick=quick)
