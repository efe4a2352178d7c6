"""The packages' boundaries, read from their import statements: the client needs nothing of the server
or the model; the server uses the client's episode runner, in-process source and (for kf-eval
--serve) its PolicyClient only; the protocol imports zenoh in protocol/session.py alone and never
torch; Rerun plumbing both sides share lives in koopmanflow/telemetry/rerun_io.py."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = {"koopmanflow/telemetry": "koopmanflow.telemetry", "protocol": "koopmanflow.protocol", "client": "koopmanflow.client", "server": "koopmanflow.server",
       "policy": "koopmanflow.policy", "envs": "koopmanflow.envs"}


def imports(path: Path, package: str) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def modules(folder: str):
    for p in sorted((ROOT / folder).glob("*.py")):
        yield p, imports(p, PKG[folder])


@pytest.mark.parametrize("path,imps", list(modules("client")), ids=lambda x: getattr(x, "name", ""))
def test_client_imports_nothing_of_server_or_policy(path, imps):
    bad = sorted(m for m in imps if m.startswith(("koopmanflow.server", "koopmanflow.policy")))
    assert not bad, f"{path.name} imports {bad}"


ALLOWED_FROM_CLIENT = {"koopmanflow.client.runner", "koopmanflow.client.inprocess"}


@pytest.mark.parametrize("path,imps", list(modules("server")), ids=lambda x: getattr(x, "name", ""))
def test_server_uses_only_the_clients_runner_and_in_process_source(path, imps):
    allowed = ALLOWED_FROM_CLIENT
    used = {m.rsplit(".", 1)[0] if m.count(".") > 2 else m for m in imps if m.startswith("koopmanflow.client")}
    assert used <= allowed, f"{path.name} imports {sorted(used - allowed)} of the client"


@pytest.mark.parametrize("path,imps", list(modules("protocol")), ids=lambda x: getattr(x, "name", ""))
def test_protocol_imports_zenoh_only_in_session_and_never_torch(path, imps):
    roots = {m.split(".")[0] for m in imps}
    assert "torch" not in roots and "mujoco" not in roots
    assert "zenoh" not in roots or path.name == "session.py", f"{path.name} imports zenoh"
    assert not any(m.startswith(("koopmanflow.client", "koopmanflow.server", "koopmanflow.policy")) for m in imps)


SCRIPT_MODULES = {p.stem for d in ("bench", "experiments", "scripts") for p in (ROOT / d).glob("*.py")}


@pytest.mark.parametrize("path,imps", list(modules("koopmanflow/telemetry")), ids=lambda x: getattr(x, "name", ""))
def test_telemetry_is_one_package_that_serves_both_sides(path, imps):
    """Rerun code lives in koopmanflow/telemetry alone; the client's half needs nothing of the server or the
    model, and rerun itself is imported inside functions only (a robot PC without the viz extra imports it)."""
    assert not any(m.startswith(("koopmanflow.server", "koopmanflow.policy")) for m in imps), path.name
    top = {m.split(".")[0] for node in ast.parse(path.read_text()).body if isinstance(node, (ast.Import, ast.ImportFrom))
           for m in ([a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""])}
    assert not top & {"rerun", "torch", "matplotlib"}, f"{path.name} imports {sorted(top & {'rerun', 'torch', 'matplotlib'})} at module level"


def test_no_rerun_code_outside_the_telemetry_package():
    for folder in ("protocol", "client", "server", "policy", "envs"):
        for p in (ROOT / folder).glob("*.py"):
            assert "import rerun" not in p.read_text(), f"{folder}/{p.name} imports rerun"


@pytest.mark.parametrize("path", sorted((ROOT / "tests").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_tests_are_a_package_that_imports_no_script(path):
    """Tests reach each other through the ``tests`` package, never through sys.path, and run the bench /
    experiment scripts as the scripts they are, never by importing them."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(f := node.func, ast.Attribute):
            on_sys_path = isinstance(f.value, ast.Attribute) and f.value.attr == "path" and getattr(f.value.value, "id", "") == "sys"
            assert not (on_sys_path or f.attr == "syspath_prepend"), f"{path.name}:{node.lineno} edits sys.path"
    roots = {m.split(".")[0] for m in imports(path, "tests")}
    assert not roots & SCRIPT_MODULES, f"{path.name} imports {sorted(roots & SCRIPT_MODULES)}"
    assert (path.parent / "__init__.py").exists(), f"{path.parent} is not a package"


def test_bench_holds_the_benchmarks_alone():
    files = sorted(p.name for p in (ROOT / "bench").iterdir() if p.name != "__pycache__")
    assert len(files) <= 6, files
