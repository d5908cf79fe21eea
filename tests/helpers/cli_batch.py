"""Run many command-line cases of the tools in ONE Python subprocess (the interpreter and
torch start once): each case is ``runpy`` of the script with its own ``sys.argv``, its exit
status and stderr recorded as a real run would give them."""
import json
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Sequence

from helpers.cli_env import cli_env

_DRIVER = r"""
import contextlib, io, json, os, runpy, sys, traceback
cases_file, results_file = sys.argv[1], sys.argv[2]  # sys.argv is each case's below
with open(cases_file) as f:
    cases = json.load(f)
results = []
for case in cases:
    err, out = io.StringIO(), io.StringIO()
    sys.argv = [str(a) for a in case["argv"]]
    old_env = {k: os.environ.get(k) for k in case.get("env", {})}
    os.environ.update(case.get("env", {}))
    code = 0
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            runpy.run_path(sys.argv[0], run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if isinstance(e.code, str):
                print(e.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
            code = 1
    for k, v in old_env.items():
        os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    results.append({"rc": code, "stderr": err.getvalue(), "stdout": out.getvalue()})
with open(results_file, "w") as f:
    json.dump(results, f)
"""


def run_batch(cases: Sequence[Dict], work_dir: Path, timeout: int = 300) -> List[Dict]:
    """``cases``: dicts with ``argv`` (script path first) and optional ``env``; returns one
    ``{"rc", "stderr", "stdout"}`` per case."""
    work_dir = Path(work_dir)
    (work_dir / "cases.json").write_text(json.dumps([{**c, "argv": [str(a) for a in c["argv"]]} for c in cases]))
    run = subprocess.run([sys.executable, "-c", _DRIVER, str(work_dir / "cases.json"), str(work_dir / "results.json")],
                         capture_output=True, text=True, env=cli_env(), timeout=timeout, cwd=work_dir)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads((work_dir / "results.json").read_text())


def one_line(result: Dict, prog: str, code: int = 2) -> str:
    """The last stderr line of a case that must end in ``<prog>: error: ...`` with ``code`` and no traceback."""
    text = result["stdout"][-1500:] + result["stderr"][-3000:]
    assert "Traceback" not in result["stderr"], text
    assert result["rc"] == code, text
    last = result["stderr"].strip().splitlines()[-1]
    assert last.startswith(f"{prog}: error: "), text
    return last
