"""Agents on the Hugging Face Hub: ``hf://ORG/REPO[@REVISION][/FILE]``.

The files are downloaded by ``huggingface_hub.hf_hub_download`` into the hub client's own cache (``HF_HOME`` /
``HF_HUB_CACHE``; ``HF_ENDPOINT`` names a mirror, ``HF_HUB_OFFLINE=1`` reads the cache only) and loaded by the same
loaders as local files:

- no FILE: the rl-zoo's layout (``rl_zoo3.push_to_hub``), ``sb3/sac-Pendulum-v1`` holding ``sac-Pendulum-v1.zip``:
  the checkpoint is ``REPO.zip``;
- a ``.zip`` beside a ``config.yml`` (an rl-zoo hub repo) is loaded as an rl-zoo run folder is: ``config.yml`` and
  ``args.yml`` through the safe YAML loader, ``vec_normalize.pkl`` (the hub's name for ``vecnormalize.pkl``) frozen;
  a ``.zip`` alone as an SB3 zip;
- a ``.onnx`` or TorchScript FILE as the local file would be (spaces from the env);
- a roa_gym agent bundle (``agent.toml`` named as FILE, or at the top of a repo without ``REPO.zip``): the card, then
  the checkpoint and the ``vecnormalize.pkl`` it names, all in one snapshot folder of the cache, which loads as the
  local bundle folder does (its sha256 checked).

Every file after the first is fetched at the commit the first one resolved to, so the checkpoint, its config and its
statistics come from one revision. :func:`fetch` returns that revision and the files' sha256; the loaded policy
carries them in ``Policy.provenance["hub"]``, which the scorecard records.
"""

from __future__ import annotations

import os
import pathlib
import re
import sys
from dataclasses import dataclass, field

from roa_gym.errors import PolicyLoadError
from roa_gym.paths import file_sha256

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PREFIX = "hf://"
_URL = re.compile(r"^hf://(?P<org>[\w.-]+)/(?P<name>[\w.-]+)(?:@(?P<rev>[\w.-]+))?(?:/(?P<file>[^@]+))?$")
_COMMIT = re.compile(r"^[0-9a-f]{40}$")
#: An rl-zoo hub repo's side files (rl_zoo3's push_to_hub / load_from_hub), beside the checkpoint.
ZOO_FILES = ("config.yml", "args.yml", "env_kwargs.yml", "vec_normalize.pkl")
#: A roa_gym agent bundle's model card (roa_gym.bundles), at the top of a repo or named as FILE.
BUNDLE_CARD = "agent.toml"
DEFAULT_ENDPOINT = "https://huggingface.co"


def is_hub_url(source: object) -> bool:
    """Whether ``source`` is an ``hf://`` agent address."""
    return isinstance(source, str) and source.startswith(PREFIX)


@dataclass(frozen=True)
class HubAddress:
    """``hf://ORG/REPO[@REVISION][/FILE]``, parsed. ``file`` None: the repo's default checkpoint, ``REPO.zip``."""

    repo: str
    revision: str | None
    file: str | None

    @property
    def filename(self) -> str:
        """The checkpoint's path in the repo."""
        return self.file or f"{self.repo.split('/', 1)[1]}.zip"

    def url(self, revision: str | None = None) -> str:
        """The address, pinned to ``revision`` where given."""
        rev = revision or self.revision
        return f"{PREFIX}{self.repo}" + (f"@{rev}" if rev else "") + f"/{self.filename}"


def parse(source: str) -> HubAddress:
    """Parse an ``hf://`` address.

    Raises:
        PolicyLoadError: not of the form ``hf://ORG/REPO[@REVISION][/FILE]``.
    """
    m = _URL.match(source.strip())
    if m is None or ".." in (m["file"] or "").split("/"):
        raise PolicyLoadError(
            f"expected a Hugging Face Hub agent as hf://ORG/REPO[@REVISION][/FILE] (e.g. hf://sb3/sac-Pendulum-v1), "
            f"actual value: {source!r}; fix the address"
        )
    return HubAddress(repo=f"{m['org']}/{m['name']}", revision=m["rev"], file=m["file"])


@dataclass
class HubCheckpoint:
    """What :func:`fetch` downloaded: local paths in the hub cache, the commit they came from, their sha256."""

    address: HubAddress
    path: pathlib.Path
    revision: str
    endpoint: str
    filename: str = ""
    side_files: dict[str, pathlib.Path] = field(default_factory=dict)

    @property
    def url(self) -> str:
        """The address pinned to the commit: ``hf://REPO@COMMIT/FILE`` (the cache answers it without a request)."""
        return f"{PREFIX}{self.address.repo}@{self.revision}/{self.filename or self.address.filename}"

    def provenance(self) -> dict:
        """The scorecard's ``provenance["hub"]``: repo, revision (commit sha), file, its sha256, the side files'."""
        return {
            "repo": self.address.repo,
            "revision": self.revision,
            "requested_revision": self.address.revision or "main",
            "file": self.filename or self.address.filename,
            "sha256": file_sha256(self.path),
            "url": self.url,
            "endpoint": self.endpoint,
            "side_files": {name: file_sha256(p) for name, p in sorted(self.side_files.items())},
        }


def _settings() -> tuple[str | None, str | None, bool]:
    """(endpoint, cache_dir, offline) as the environment says now (the client reads its variables at import)."""
    endpoint = os.environ.get("HF_ENDPOINT") or None
    cache = os.environ.get("HF_HUB_CACHE") or (
        os.path.join(os.environ["HF_HOME"], "hub") if os.environ.get("HF_HOME") else None)
    offline = (os.environ.get("HF_HUB_OFFLINE") or "").strip().upper() in ("1", "ON", "YES", "TRUE")
    return (endpoint.rstrip("/") if endpoint else None), cache, offline


def _client():
    try:
        import huggingface_hub
        from huggingface_hub import errors
    except ImportError:
        raise PolicyLoadError(
            "expected huggingface_hub for an hf:// agent, actual value: not installed; pip install 'roa-gym[hub]'"
        ) from None
    return huggingface_hub, errors


def _predownload_hint(addr: HubAddress, cache: str | None) -> str:
    rev = f" --revision {addr.revision}" if addr.revision else ""
    where = cache or "~/.cache/huggingface/hub"
    return (f"pre-download it where there is a network: `hf download {addr.repo}{rev}` (`huggingface-cli download` "
            f"with huggingface_hub < 1.0), and give this machine that cache ({where}, or set HF_HOME)")


def _commit_of(path: str, filename: str) -> str:
    """The commit sha of a file in the hub cache: ``.../snapshots/<commit>/<filename>``."""
    parts = pathlib.PurePath(path).parts
    depth = len(pathlib.PurePosixPath(filename).parts)
    commit = parts[-depth - 1] if len(parts) > depth else ""
    if not _COMMIT.match(commit) or parts[-depth - 2] != "snapshots":
        raise PolicyLoadError(f"expected a hub cache path .../snapshots/<commit>/{filename}, actual value: {path}; "
                              "clear the cache entry and download again")
    return commit


def fetch(source: str, *, endpoint: str | None = None, cache_dir: str | None = None) -> HubCheckpoint:
    """Download (or find in the cache) an ``hf://`` agent's checkpoint and, for a ``.zip``, the rl-zoo side files
    beside it, all at one commit.

    Args:
        source: ``hf://ORG/REPO[@REVISION][/FILE]``.
        endpoint, cache_dir: the hub and the cache (default: ``HF_ENDPOINT`` / ``HF_HOME`` / ``HF_HUB_CACHE`` as set
            now, else the client's defaults). ``HF_HUB_OFFLINE=1``: the cache only.

    Raises:
        PolicyLoadError: one line: a bad address, no such repo / revision / file, or not cached and the hub not
            reachable (what was tried, and how to pre-download).
    """
    addr = parse(source)
    hf, errors = _client()
    env_endpoint, env_cache, offline = _settings()
    endpoint = (endpoint or env_endpoint or None)
    cache_dir = cache_dir or env_cache
    shown = endpoint or DEFAULT_ENDPOINT
    kw = {"endpoint": endpoint, "cache_dir": cache_dir, "local_files_only": offline}
    # no FILE: the rl-zoo's <REPO>.zip, else a roa_gym agent bundle's agent.toml at the repo's top
    candidates = [addr.filename] if addr.file else [addr.filename, BUNDLE_CARD]
    main, name, not_cached = None, addr.filename, False
    for name in candidates:
        try:  # once the hub proved unreachable, the next candidate is looked for in the cache only (no 2nd wait)
            main = hf.hf_hub_download(addr.repo, name, revision=addr.revision,
                                      **{**kw, "local_files_only": kw["local_files_only"] or not_cached})
            break
        except errors.LocalEntryNotFoundError:  # (a subclass of EntryNotFoundError: caught first)
            not_cached = True
        except errors.RepositoryNotFoundError:
            raise PolicyLoadError(
                f"expected a model repo {addr.repo} on {shown}, actual value: not found (or private / gated: log in "
                "with `hf auth login`); check the name, e.g. hf://sb3/sac-Pendulum-v1") from None
        except errors.RevisionNotFoundError:
            raise PolicyLoadError(
                f"expected revision {addr.revision!r} of {addr.repo} on {shown}, actual value: no such branch, tag "
                "or commit; fix @REVISION or leave it out (main)") from None
        except errors.EntryNotFoundError:
            pass
        except errors.HfHubHTTPError as e:
            msg = " ".join(str(e).split())[:200]
            raise PolicyLoadError(f"expected {addr.url()} from {shown}, actual value: {msg}; try again later, or "
                                  f"{_predownload_hint(addr, cache_dir)}") from None
    if main is None and not_cached:
        why = "offline (HF_HUB_OFFLINE=1)" if offline else f"{shown} could not be reached"
        raise PolicyLoadError(
            f"expected {addr.url()} in the hub cache ({cache_dir or 'the default cache'}) or from {shown}, actual "
            f"value: not cached, and {why}; {_predownload_hint(addr, cache_dir)}")
    if main is None:
        tried = " or ".join(candidates)
        raise PolicyLoadError(
            f"expected {tried} in hf://{addr.repo} on {shown}, actual value: no such file; name the checkpoint: "
            f"hf://{addr.repo}/FILE (an rl-zoo repo holds <algo>-<EnvId>.zip)")
    commit = _commit_of(main, name)
    out = HubCheckpoint(address=addr, path=pathlib.Path(main), revision=commit, endpoint=shown, filename=name)
    folder = str(pathlib.PurePosixPath(name).parent)
    if name.endswith(".zip"):
        for side in ZOO_FILES:
            found = _side_file(hf, errors, addr, _join(folder, side), commit, kw, cache_dir)
            if found is not None:
                out.side_files[side] = found
    elif pathlib.PurePosixPath(name).name == BUNDLE_CARD:
        for rel in _bundle_files(out.path, addr):
            found = _side_file(hf, errors, addr, _join(folder, rel), commit, kw, cache_dir)
            if found is None:
                raise PolicyLoadError(
                    f"expected {rel}, named in agent.toml of hf://{addr.repo}@{commit}, in the repo, actual value: "
                    "no such file; upload it beside agent.toml")
            out.side_files[rel] = found
    return out


def _join(folder: str, name: str) -> str:
    return name if folder in ("", ".") else f"{folder}/{name}"


def _bundle_files(card_path: pathlib.Path, addr: HubAddress) -> list[str]:
    """The files an agent bundle's ``agent.toml`` names (its checkpoint, a ``vecnormalize.pkl``), relative to it."""
    try:
        raw = tomllib.loads(card_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise PolicyLoadError(f"expected valid TOML in agent.toml of hf://{addr.repo}, actual value: {e}; fix the "
                              "file on the hub") from None
    if str(raw.get("algorithm", "")).strip().lower() == "callable":
        raise PolicyLoadError(
            f"expected an agent bundle with a checkpoint file in hf://{addr.repo}, actual value: algorithm = "
            f"\"callable\" ({raw.get('checkpoint')!r} is code, which is not downloaded); install its module and pass "
            "--agent pkg.mod:fn")
    names = [raw.get("checkpoint")]
    norm = (raw.get("observation") or {}).get("normalize") if isinstance(raw.get("observation"), dict) else None
    if isinstance(norm, str):
        names.append(norm)
    out = []
    for rel in names:
        if not isinstance(rel, str) or not rel or ".." in pathlib.PurePosixPath(rel).parts or rel.startswith("/"):
            raise PolicyLoadError(f"expected file names inside the repo in agent.toml of hf://{addr.repo}, actual "
                                  f"value: {rel!r}; fix checkpoint = / normalize =")
        out.append(rel)
    return out


def _side_file(hf, errors, addr: HubAddress, rel: str, commit: str, kw: dict, cache_dir: str | None):
    """A side file at ``commit``: its cached path, None where the repo has none, fetched where not cached yet."""
    cached = hf.try_to_load_from_cache(addr.repo, rel, cache_dir=cache_dir, revision=commit)
    if isinstance(cached, str):
        return pathlib.Path(cached)
    if cached is not None:  # the cache records that the commit has no such file
        return None
    try:
        return pathlib.Path(hf.hf_hub_download(addr.repo, rel, revision=commit, **kw))
    except errors.LocalEntryNotFoundError:  # (a subclass of EntryNotFoundError: caught first)
        raise PolicyLoadError(
            f"expected {rel} of hf://{addr.repo}@{commit} in the hub cache beside its checkpoint, actual value: not "
            f"cached (the checkpoint is), and the hub cannot be reached; {_predownload_hint(addr, cache_dir)}"
        ) from None
    except errors.EntryNotFoundError:
        return None


__all__ = ["HubAddress", "HubCheckpoint", "ZOO_FILES", "fetch", "is_hub_url", "parse"]
