"""The docker files refer to what exists: COPY sources, entry points that are console scripts."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_dockerfiles_copy_existing_paths_and_run_registered_scripts():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name in ("Dockerfile.server", "Dockerfile.client"):
        text = (ROOT / "docker" / name).read_text()
        for src in re.findall(r"^COPY (\S+)", text, re.M):
            assert (ROOT / src).exists(), f"{name}: COPY {src} does not exist"
        entry = re.search(r'^ENTRYPOINT \["([^"]+)"\]', text, re.M).group(1)
        assert entry in scripts, f"{name}: {entry} is not a console script"


def test_compose_services_use_client_mode_through_the_router():
    text = (ROOT / "docker" / "compose.yaml").read_text()
    for svc in ("router:", "server:", "client:"):
        assert svc in text
    assert text.count('"--mode", "client"') == 2 and text.count("tcp/router:7447") == 2


def test_compose_default_checkpoint_is_the_bundled_one():
    text = (ROOT / "docker" / "compose.yaml").read_text()
    default = re.search(r"\$\{CKPT:-([^}]+)\}", text).group(1)
    assert (ROOT / "docker" / default / "config.json").exists(), default  # relative to docker/


def test_server_image_takes_the_torch_index_as_a_build_argument():
    text = (ROOT / "docker" / "Dockerfile.server").read_text()
    assert "ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu" in text
    assert '--index-url "${TORCH_INDEX}"' in text and "--build-arg TORCH_INDEX=" in text
