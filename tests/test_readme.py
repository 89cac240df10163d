"""Every command the README shows is exercised here (or is `make demo` itself, see tests/e2e).

- the Python and curl examples run verbatim (but for the port) against a real reward service;
- every ``python -m module --flag ...`` line names a module whose ``--help`` works and lists
  every flag the line uses;
- the make targets it names exist.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dance.data.synth_music import synth_track
from dance.reward import export
from flowdance_client import RewardClient
from services.common.server import ServerThread
from services.reward.app import create_app
from services.reward.settings import RewardSettings

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def _python_m_lines() -> list[list[str]]:
    commands = []
    for block in _blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("#", 1)[0].strip().rstrip("&").strip()
            if "python -m " in line:
                words = shlex.split(line[line.index("python -m "):])
                commands.append(words)
    return commands


def test_readme_opens_with_the_two_commands():
    first_block = _blocks("bash")[0]
    assert first_block.splitlines()[0].startswith("make demo")
    assert first_block.splitlines()[1].startswith("make test")
    makefile = (REPO / "Makefile").read_text()
    for target in ("setup", "demo", "test", "test-all"):
        assert re.search(rf"^{target}:", makefile, flags=re.M), target


@pytest.mark.parametrize("words", _python_m_lines(), ids=lambda w: " ".join(w[:4]))
def test_every_python_m_command_exists_with_its_flags(words):
    module = words[2]
    helped = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True,
                            cwd=REPO, timeout=120)
    assert helped.returncode == 0, helped.stderr[-2000:]
    # After a bare "--" the words belong to the command a launcher runs (clients.rl.ray_train -> clients.rl.train).
    own = words[3:words.index("--")] if "--" in words else words[3:]
    for word in own:
        if word.startswith("--"):
            flag = word.split("=", 1)[0]
            assert flag in helped.stdout, f"{module} --help does not list {flag}"


@pytest.fixture(scope="module")
def reward_service(tmp_path_factory):
    models = tmp_path_factory.mktemp("models")
    assert export.main(["--config", "small", "--untrained", "--out", str(models)]) == 0
    settings = RewardSettings(model_dir=models, ort_intra_op_threads=1, log_level="warning")
    with ServerThread(create_app(settings)) as running:
        with RewardClient(running.url) as client:
            client.wait_ready(60)
        yield running.url


@pytest.fixture()
def demo_cwd(tmp_path):
    """A folder laid out like after `make demo`, holding the song the examples use."""
    song = re.search(r"demo-out/corpus/music/(m\w+)\.wav", README).group(1)
    (tmp_path / "demo-out/corpus/music").mkdir(parents=True)
    synth_track(tmp_path / f"demo-out/corpus/music/{song}.wav", bpm=100.0, genre=song[1:3], seconds=4.0, seed=0)
    return tmp_path


def test_python_example_runs(reward_service, demo_cwd):
    (example,) = [b for b in _blocks("python") if "RewardClient" in b]
    example = example.replace("http://127.0.0.1:8000", reward_service)
    ran = subprocess.run([sys.executable, "-c", example], cwd=demo_cwd, capture_output=True, text=True,
                         timeout=300, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert ran.returncode == 0, ran.stderr[-3000:]
    similarity = json.loads(ran.stdout.strip().replace(" ", ",").replace("[,", "["))
    assert len(similarity) == 1 and -1.0 <= similarity[0] <= 1.0


@pytest.mark.skipif(not (shutil.which("curl") and shutil.which("jq")), reason="needs curl and jq on PATH")
def test_curl_example_runs(reward_service, demo_cwd):
    (example,) = [b for b in _blocks("bash") if "curl" in b and "/reward" in b]
    script = example.replace("http://127.0.0.1:8000", reward_service)
    ran = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=demo_cwd, capture_output=True,
                         text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr[-3000:]
    similarity = json.loads(ran.stdout)["similarity"]
    assert similarity["shape"] == [1] and -1.0 <= similarity["data"][0] <= 1.0


def test_tritonclient_example_runs(reward_service, tmp_path):
    (example,) = [b for b in _blocks("python") if "tritonclient" in b]
    example = example.replace("127.0.0.1:8000", reward_service.removeprefix("http://"))
    ran = subprocess.run([sys.executable, "-c", example], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert ran.returncode == 0, ran.stderr[-3000:]
    similarity = json.loads(ran.stdout.strip().replace(" ", ",").replace("[,", "["))
    assert len(similarity) == 1 and -1.0 <= similarity[0] <= 1.0
