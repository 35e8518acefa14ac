"""pyright (basic mode, ``[tool.pyright]`` in pyproject.toml) on ctjax/, against a baseline of the
errors it reports today.

    python .ci/pyright_baseline.py            # CI: fail on any error beyond the baseline
    python .ci/pyright_baseline.py --update   # after fixing errors: write the lower counts

The baseline (``.ci/pyright-baseline.json``) counts errors per file and rule. A file or rule whose
count grows fails, and its errors are printed; a count that falls is reported, so that the baseline
can be lowered. Most of the baselined errors are annotations narrower than what the code accepts
(a ``jaxtyping`` ``Array`` parameter that is also given NumPy arrays, ``tuple[str, ...]`` fields
built from lists, ``Optional`` fields whose presence the constructor checks).
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / ".ci" / "pyright-baseline.json"
#: optional extras (``ctjax[blender]``, ``ctjax[usd]``): an unresolved import of one is not an error of the code
OPTIONAL_MODULES = ("bpy", "pxr")


def run_pyright() -> list[dict]:
    env = dict(os.environ, PYRIGHT_PYTHON_IGNORE_WARNINGS="1")
    proc = subprocess.run(["pyright", "--outputjson"], cwd=ROOT, env=env, capture_output=True, text=True)
    try:
        report = json.loads(proc.stdout)
    except json.JSONDecodeError:
        sys.exit(f"pyright did not run (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return [d for d in report["generalDiagnostics"] if d["severity"] == "error" and not _optional_import(d)]


def _optional_import(d: dict) -> bool:
    return d.get("rule") == "reportMissingImports" and any(f'"{m}' in d["message"] for m in OPTIONAL_MODULES)


def counts(errors: list[dict]) -> dict[str, dict[str, int]]:
    out: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for d in errors:
        out[str(Path(d["file"]).resolve().relative_to(ROOT))][d.get("rule", "error")] += 1
    return {f: dict(sorted(c.items())) for f, c in sorted(out.items())}


def main() -> int:
    errors = run_pyright()
    now = counts(errors)
    if "--update" in sys.argv:
        BASELINE.write_text(json.dumps(now, indent=1) + "\n")
        print(f"pyright: {len(errors)} errors baselined in {len(now)} files ({BASELINE.relative_to(ROOT)})")
        return 0
    base = json.loads(BASELINE.read_text())
    grown = [(f, r) for f, rules in now.items() for r, n in rules.items() if n > base.get(f, {}).get(r, 0)]
    fell = [(f, r) for f, rules in base.items() for r, n in rules.items() if now.get(f, {}).get(r, 0) < n]
    for f, r in grown:
        print(f"{f}: {r}: {now[f][r]} errors, baseline {base.get(f, {}).get(r, 0)}:")
        for d in errors:
            if str(Path(d["file"]).resolve().relative_to(ROOT)) == f and d.get("rule", "error") == r:
                print(f"  {f}:{d['range']['start']['line'] + 1}: {d['message'].splitlines()[0]}")
    if fell:
        print("pyright: fewer errors than the baseline in " + ", ".join(f"{f} ({r})" for f, r in fell)
              + ": lower it with `python .ci/pyright_baseline.py --update`")
    total = sum(n for rules in base.values() for n in rules.values())
    print(f"pyright (basic): {len(errors)} errors, baseline {total}" + (": new errors above" if grown else ""))
    return 1 if grown else 0


if __name__ == "__main__":
    sys.exit(main())
