"""A run, and the command line that starts it, import no analysis library and no other
command's modules (issue 12).

python-control (which loads scipy.signal and matplotlib), matplotlib, scipy.signal,
scipy.optimize and pyarrow cost 1.3-2.3 s of a fresh process (importing the command line
took 1.7-1.9 s with them, 0.37 s without, at load 2-2.7); a run needs none of them, so
`bbw run` builds only its own parser and runs a scenario without loading them (they load
where a stability certificate, an identification, a figure, a KPI table or a frequency
response is made: `bbw run sweep` loads scipy.signal for its KPIs).
Checked in a fresh interpreter, the only place where "not imported" means anything.
"""

from __future__ import annotations

import json
import subprocess
import sys

ANALYSIS_LIBRARIES = ("control", "matplotlib", "scipy.signal", "scipy.optimize", "pyarrow")
#: Modules of the other commands, which `bbw run` does not parse for (0.4 s with theirs).
OTHER_COMMANDS = ("bbw.sessions.cli.analyze", "bbw.sessions.cli.replay", "bbw.sessions.batch")

_PROBE = """
import contextlib, io, json, sys
from bbw.sessions.cli.main import main
with contextlib.redirect_stdout(io.StringIO()):
    status = main(["run", "step", "--json"])
print(json.dumps({"status": status, "loaded": [m for m in %r if m in sys.modules]}))
"""


def test_a_run_loads_no_analysis_library() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE % ((*ANALYSIS_LIBRARIES, *OTHER_COMMANDS),)],
                         capture_output=True, text=True, timeout=120, check=True)
    probe = json.loads(out.stdout.strip().splitlines()[-1])
    assert probe == {"status": 0, "loaded": []}, out.stderr[-2000:]
