"""The install is reproducible: constraints.txt pins every dependency pyproject.toml names (what
make venv installs), the viz extra's numpy is one pyarrow imports beside, and the viz stack imports."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(req: str) -> str:
    return re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0].strip().lower().replace("_", "-")


def test_constraints_pin_every_dependency_of_pyproject():
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = {_name(r) for r in proj["dependencies"]}
    for reqs in proj["optional-dependencies"].values():
        wanted |= {_name(r) for r in reqs if not r.startswith("koopmanflow")}
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, ver = line.partition("==")
            assert ver, f"constraints.txt: {line!r} is not NAME==VERSION"
            pins[name.strip().lower().replace("_", "-")] = ver.strip()
    missing = sorted(wanted - set(pins))
    assert not missing, f"constraints.txt pins no version of {missing}: regenerate it (its header says how)"
    assert pins["torch"].startswith("2.13.0") and int(pins["numpy"].split(".")[0]) >= 2


def test_the_viz_extra_imports_with_its_numpy():
    import matplotlib  # noqa: F401
    import numpy as np
    import pyarrow as pa

    from koopmanflow.telemetry.rerun_io import import_rerun

    assert int(np.__version__.split(".")[0]) >= 2
    assert pa.array(np.arange(3)).to_pylist() == [0, 1, 2]
    rr = import_rerun()
    assert hasattr(rr, "RecordingStream")
