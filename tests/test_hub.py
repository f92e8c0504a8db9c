"""``--agent hf://ORG/REPO[@REV][/FILE]``: the real ``huggingface_hub`` download code against a local mirror.

Nothing here reaches the Hugging Face Hub. A small HTTP server on 127.0.0.1 (a thread of this test) answers the two
requests ``hf_hub_download`` makes, as the hub does: ``HEAD /{repo}/resolve/{revision}/{file}`` with
``X-Repo-Commit``, ``ETag`` (a git blob sha1 for small files; for LFS files a 302 to a CDN address with
``X-Linked-Etag`` = the file's sha256 and ``X-Linked-Size``), then ``GET`` of the file, and 404s with the hub's
``X-Error-Code`` (RepoNotFound, RevisionNotFound, EntryNotFound). ``HF_ENDPOINT`` points the client at it and
``HF_HOME`` at a temporary folder, so the client runs its whole download path (metadata, redirects, blob store,
snapshot symlinks, refs/main) and the cache it leaves is the one ``hf download`` would leave. A mirror rather than a
cache laid out by hand: a hand-made cache would test roa_gym's reading of the cache, not the download.

The mirror's repos are laid out as the rl-zoo's hub repos are (``rl_zoo3.push_to_hub``: ``<algo>-<EnvId>.zip``,
``config.yml``, ``args.yml``, ``env_kwargs.yml``, ``vec_normalize.pkl`` where the run normalises), from the shipped
``agents/rl-zoo`` run folders.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest

from roa_gym.cli import main
from roa_gym.errors import PolicyLoadError
from roa_gym.policies import checkpoint_of, load_policy
from roa_gym.policies.hub import parse

REPO = Path(__file__).resolve().parents[1]
ZOO = REPO / "agents" / "rl-zoo"
BUNDLE = REPO / "agents" / "sac-pendulum-yin-state"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
TINY = ["--horizon", "5", "--n-check", "0", "--restarts", "1", "--steps", "1", "--episodes", "1", "--quiet"]
_LFS = (".zip", ".pkl", ".onnx", ".pt")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _zoo_repo(run: Path, algo: str, root: Path) -> Path:
    """An rl-zoo hub repo (push_to_hub's file names) from a shipped run folder."""
    env_id = run.name.rsplit("_", 1)[0]
    repo = root / "sb3" / f"{algo}-{env_id}"
    repo.mkdir(parents=True)
    (repo / f"{algo}-{env_id}.zip").write_bytes((run / f"{env_id}.zip").read_bytes())
    for name in ("config.yml", "args.yml"):
        (repo / name).write_bytes((run / env_id / name).read_bytes())
    (repo / "env_kwargs.yml").write_text("{}\n")
    if (run / env_id / "vecnormalize.pkl").is_file():
        (repo / "vec_normalize.pkl").write_bytes((run / env_id / "vecnormalize.pkl").read_bytes())
    (repo / "README.md").write_text(f"# {algo.upper()} Agent playing {env_id}\n")
    return repo


class _Hub(BaseHTTPRequestHandler):
    """The hub's ``resolve`` endpoint over the folder ``server.root`` (``root/ORG/NAME/FILE``), at one commit."""

    def log_message(self, *args):  # quiet
        pass

    def do_HEAD(self):
        self._answer(body=False)

    def do_GET(self):
        self._answer(body=True)

    def _send(self, code: int, headers: dict, data: bytes = b"", body: bool = True):
        self.send_response(code)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if body and data:
            self.wfile.write(data)

    def _answer(self, body: bool):
        path = unquote(urlsplit(self.path).path)
        self.server.log.append((self.command, path))
        if path.startswith("/cdn/"):  # the "CDN" an LFS file redirects to
            blob = self.server.blobs.get(path[len("/cdn/"):])
            return self._send(200, {}, blob, body) if blob is not None else self._send(404, {})
        parts = path.lstrip("/").split("/", 4)
        if len(parts) < 5 or parts[2] != "resolve":
            return self._send(404, {"X-Error-Code": "RepoNotFound"})
        org, name, _, rev, file = parts
        repo = self.server.root / org / name
        if not repo.is_dir():
            return self._send(404, {"X-Error-Code": "RepoNotFound", "X-Error-Message": "Repository not found"})
        if rev not in ("main", COMMIT):
            return self._send(404, {"X-Error-Code": "RevisionNotFound"})
        target = repo / file
        if not target.is_file():
            return self._send(404, {"X-Error-Code": "EntryNotFound", "X-Repo-Commit": COMMIT})
        data = target.read_bytes()
        if target.suffix in _LFS:
            sha = _sha256(data)
            self.server.blobs[sha] = data
            host = self.headers.get("Host")
            return self._send(302, {"X-Repo-Commit": COMMIT, "X-Linked-Etag": f'"{sha}"',
                                    "X-Linked-Size": str(len(data)), "ETag": '"not-the-file"',
                                    "Location": f"http://{host}/cdn/{sha}"}, b"", body)
        git_sha = hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()
        return self._send(200, {"X-Repo-Commit": COMMIT, "ETag": f'"{git_sha}"'}, data, body)


@pytest.fixture
def mirror(tmp_path, monkeypatch):
    """A hub mirror on 127.0.0.1 with sb3/sac-Pendulum-v1 and sb3/a2c-Pendulum-v1 (VecNormalize); HF_ENDPOINT points
    at it and HF_HOME at an empty temporary folder."""
    root = tmp_path / "hub-repos"
    _zoo_repo(ZOO / "sac" / "Pendulum-v1_1", "sac", root)
    _zoo_repo(ZOO / "a2c" / "Pendulum-v1_1", "a2c", root)
    bundle = root / "roa" / "sac-pendulum-yin-state"  # a roa_gym agent bundle, uploaded as its folder
    bundle.mkdir(parents=True)
    for name in ("agent.toml", "model.zip"):
        (bundle / name).write_bytes((BUNDLE / name).read_bytes())
    (root / "roa" / "code-agent").mkdir()
    (root / "roa" / "code-agent" / "agent.toml").write_text(
        'format = 1\nalgorithm = "callable"\ncheckpoint = "evil.module:policy"\n')
    (root / "sb3" / "empty").mkdir()
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hub)
    server.root, server.log, server.blobs = root, [], {}
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url, home = f"http://127.0.0.1:{server.server_address[1]}", tmp_path / "hf-home"
    monkeypatch.setenv("HF_ENDPOINT", url)
    monkeypatch.setenv("HF_HOME", str(home))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setenv("HF_HUB_DISABLE_TELEMETRY", "1")
    # The client reads these variables once, at import (which may have happened in an earlier test): its own
    # requests beside the download (e.g. the agent-harness registry at {ENDPOINT}/api/agent-harnesses) and its
    # token and registry files must use the mirror and the temporary home too, never huggingface.co or ~/.cache.
    from huggingface_hub import constants

    template = url + "/{repo_id}/resolve/{revision}/{filename}"
    for name, value in {"ENDPOINT": url, "HUGGINGFACE_CO_URL_TEMPLATE": template,
                        "HF_HOME": str(home), "HF_HUB_CACHE": str(home / "hub"),
                        "AGENT_HARNESSES_PATH": str(home / ".agent_harnesses.json"),
                        "HF_TOKEN_PATH": str(home / "token"), "HF_STORED_TOKENS_PATH": str(home / "stored_tokens"),
                        "HF_HUB_OFFLINE": False, "HF_HUB_DISABLE_TELEMETRY": True}.items():
        if hasattr(constants, name):
            monkeypatch.setattr(constants, name, value)
    yield server
    server.shutdown()
    server.server_close()


def _obs(n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(0)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.cos(th), np.sin(th), rng.uniform(-8, 8, n)], axis=1).astype(np.float32)


@pytest.mark.slow
def test_cli_evaluates_a_hub_agent_and_the_scorecard_names_repo_revision_sha(mirror, tmp_path, capsys):
    out = tmp_path / "card.json"
    rc = main(["evaluate", "--agent", "hf://sb3/sac-Pendulum-v1", "--task", "pendulum-v1", *TINY, "--out", str(out)])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    assert f"from the Hugging Face Hub: `hf://sb3/sac-Pendulum-v1@{COMMIT}/sac-Pendulum-v1.zip`" in printed.out
    card = json.loads(out.read_text())
    zip_sha = _sha256((ZOO / "sac/Pendulum-v1_1/Pendulum-v1.zip").read_bytes())
    hub = card["provenance"]["hub"]
    assert (hub["repo"], hub["revision"], hub["file"], hub["sha256"]) == (
        "sb3/sac-Pendulum-v1", COMMIT, "sac-Pendulum-v1.zip", zip_sha)
    assert hub["url"] == f"hf://sb3/sac-Pendulum-v1@{COMMIT}/sac-Pendulum-v1.zip"
    assert set(hub["side_files"]) == {"config.yml", "args.yml", "env_kwargs.yml"}  # this run has no VecNormalize
    assert card["agent"]["sha256"] == zip_sha and card["agent"]["algorithm"] == "SAC"
    assert card["agent"]["path"] == "hf://sb3/sac-Pendulum-v1" and card["agent"]["name"] == "sac-Pendulum-v1"
    # the real download path ran: a HEAD on the hub, the 302 to the "CDN" followed, the file in the client's cache
    assert ("HEAD", "/sb3/sac-Pendulum-v1/resolve/main/sac-Pendulum-v1.zip") in mirror.log
    assert not [p for _, p in mirror.log if not p.startswith(("/sb3/", "/cdn/", "/api/agent-harnesses"))]
    assert ("GET", f"/cdn/{zip_sha}") in mirror.log
    snap = tmp_path / "hf-home/hub/models--sb3--sac-Pendulum-v1/snapshots" / COMMIT / "sac-Pendulum-v1.zip"
    assert snap.is_file() and _sha256(snap.read_bytes()) == zip_sha
    assert (tmp_path / "hf-home/hub/models--sb3--sac-Pendulum-v1/refs/main").read_text() == COMMIT


def test_hub_agent_acts_as_the_local_run_folder_vecnormalize_included(mirror):
    obs = _obs()
    for algo in ("sac", "a2c"):
        local = load_policy(ZOO / algo / "Pendulum-v1_1")
        hub = load_policy(f"hf://sb3/{algo}-Pendulum-v1")
        np.testing.assert_array_equal(hub.act(obs), local.act(obs))
        assert (hub.normalizer is None) == (local.normalizer is None) == (algo == "sac")
        assert hub.card.task == "Pendulum-v1" and hub.algo == algo.upper()
        assert hub.sha256 == local.sha256 == hub.provenance["hub"]["sha256"]
    assert "vec_normalize.pkl" in hub.provenance["hub"]["side_files"]  # the a2c repo's statistics were used
    np.testing.assert_array_equal(hub.normalizer.mean, local.normalizer.mean)


def test_pinned_commit_in_the_cache_loads_without_a_request_and_offline(mirror, monkeypatch):
    first = load_policy("hf://sb3/sac-Pendulum-v1")
    n = len(mirror.log)
    again = load_policy(f"hf://sb3/sac-Pendulum-v1@{COMMIT}/sac-Pendulum-v1.zip")
    assert len(mirror.log) == n  # a commit already in the cache: no request at all
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    offline = load_policy("hf://sb3/sac-Pendulum-v1")  # main resolved through the cache's refs/main
    assert len(mirror.log) == n
    assert first.sha256 == again.sha256 == offline.sha256
    assert offline.provenance["hub"]["revision"] == COMMIT
    assert checkpoint_of("hf://sb3/sac-Pendulum-v1")[0].name == "sac-Pendulum-v1.zip"


def test_offline_without_a_cache_is_one_line_saying_what_was_tried_and_how_to_predownload(mirror, monkeypatch,
                                                                                           capsys):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    rc = main(["evaluate", "--agent", "hf://sb3/sac-Pendulum-v1", "--task", "pendulum-v1", *TINY])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1, err
    assert "hf://sb3/sac-Pendulum-v1" in err and "offline (HF_HUB_OFFLINE=1)" in err
    assert "`hf download sb3/sac-Pendulum-v1`" in err and "huggingface-cli download" in err
    assert mirror.log == []  # offline: nothing asked


@pytest.mark.slow
def test_unreachable_hub_without_a_cache_is_one_line(mirror, monkeypatch, caplog):
    """The client's whole path against a refused port: its HEAD, then (no cached file) its retries with backoff, then
    roa_gym's one line. The backoff's waits (1 + 2 + 4 + 8 + 8 s by default, ``http_backoff``'s keyword defaults:
    about 23 s) are cut to 1/100 of them; the retries still run, each a real connection attempt."""
    import socket

    from huggingface_hub.utils import _http

    waits = {"base_wait_time": 0.01, "max_wait_time": 0.08}
    assert set(waits) <= set(_http.http_backoff.__kwdefaults__)  # the client's names for them
    for k, v in waits.items():
        monkeypatch.setitem(_http.http_backoff.__kwdefaults__, k, v)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    with caplog.at_level(logging.WARNING, logger="huggingface_hub"), \
            pytest.raises(PolicyLoadError, match=r"could not be reached.*hf download sb3/sac-Pendulum-v1") as e:
        load_policy("hf://sb3/sac-Pendulum-v1")
    assert "\n" not in str(e.value)
    retries = [r for r in caplog.records if r.getMessage().startswith("Retrying in 0.0")]
    assert len(retries) == _http.http_backoff.__kwdefaults__["max_retries"]  # the backoff ran, with the short waits


@pytest.mark.parametrize("source, match", [
    ("hf://sb3/no-such-repo", r"expected a model repo sb3/no-such-repo .* not found"),
    ("hf://sb3/sac-Pendulum-v1/other.zip", r"expected other.zip in hf://sb3/sac-Pendulum-v1 .* no such file"),
    ("hf://sb3/sac-Pendulum-v1@v9", r"expected revision 'v9' of sb3/sac-Pendulum-v1 .* no such branch"),
    ("hf://sb3/sac-Pendulum-v1/README.md", r"expected an SB3 .zip, ONNX .onnx, TorchScript .pt or agent.toml on the"),
    ("hf://roa/code-agent", r"expected an agent bundle with a checkpoint file .* algorithm = \"callable\""),
    ("hf://sb3/empty", r"expected empty.zip or agent.toml in hf://sb3/empty .* no such file"),
    ("hf://sac-Pendulum-v1", r"expected a Hugging Face Hub agent as hf://ORG/REPO"),
])
def test_hub_errors_are_one_line(mirror, source, match):
    with pytest.raises(PolicyLoadError, match=match) as e:
        load_policy(source)
    assert "\n" not in str(e.value)


def test_address_parsing():
    a = parse("hf://sb3/sac-Pendulum-v1")
    assert (a.repo, a.revision, a.filename) == ("sb3/sac-Pendulum-v1", None, "sac-Pendulum-v1.zip")
    b = parse(f"hf://me/agents@{COMMIT}/runs/policy.onnx")
    assert (b.repo, b.revision, b.filename) == ("me/agents", COMMIT, "runs/policy.onnx")
    assert b.url() == f"hf://me/agents@{COMMIT}/runs/policy.onnx"
    with pytest.raises(PolicyLoadError):
        parse("hf://me/agents/../../etc/passwd")


def test_load_model_from_the_hub_comes_with_the_repos_vecnormalize(mirror):
    from stable_baselines3.common.vec_env import VecNormalize

    from roa_gym import load_model
    from roa_gym.policies import load_vecnormalize

    model = load_model("hf://sb3/a2c-Pendulum-v1", verbose=0)
    vn = model.get_vec_normalize_env()
    assert isinstance(vn, VecNormalize) and vn.envs[0].unwrapped.spec.id == "Pendulum-v1"
    saved = load_vecnormalize(ZOO / "a2c/Pendulum-v1_1/Pendulum-v1/vecnormalize.pkl")
    np.testing.assert_allclose(vn.obs_rms.mean, saved.mean)
    model.learn(16)
    assert model.num_timesteps >= 16


def test_an_agent_bundle_on_the_hub_loads_as_its_folder_does(mirror):
    local = load_policy(BUNDLE)
    hub = load_policy("hf://roa/sac-pendulum-yin-state")  # no <REPO>.zip there: its agent.toml
    obs = np.random.default_rng(0).uniform(-2, 2, (32, 2))
    np.testing.assert_array_equal(hub.act(obs), local.act(obs))
    prov = hub.provenance["hub"]
    assert (prov["file"], prov["revision"], set(prov["side_files"])) == ("agent.toml", COMMIT, {"model.zip"})
    assert prov["side_files"]["model.zip"] == hub.sha256 == local.sha256  # the checkpoint, as agent.toml's sha256
    assert hub.card.name == "sac-pendulum-yin-state" and hub.source == prov["url"]
    assert checkpoint_of("hf://roa/sac-pendulum-yin-state")[0].name == "model.zip"  # the suites' "done?" hash


def test_load_model_of_an_agent_bundle_on_the_hub(mirror):
    from stable_baselines3 import SAC

    from roa_gym import load_model

    model = load_model("hf://roa/sac-pendulum-yin-state", verbose=0)
    assert isinstance(model, SAC) and model.get_env() is not None  # the card's env id, roa_gym/YinPendulum-v0
    obs = np.random.default_rng(0).uniform(-2, 2, (8, 2))
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], load_policy(BUNDLE).act(obs))
