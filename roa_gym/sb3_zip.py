"""Reading SB3 / sb3-contrib checkpoint zips without loading them: the ``data`` entry and the algorithm.

Used by :mod:`roa_gym.bundles` (the model card records the algorithm) and :mod:`roa_gym.policies.sb3` (which
loads the policy); nothing here imports stable-baselines3 or unpickles anything.
"""

from __future__ import annotations

import base64
import json
import pathlib
import zipfile

from roa_gym.errors import PolicyLoadError
from roa_gym.safe_pickle import pickle_globals

#: canonical name -> (package, class); each class is named as its algorithm.
ALGOS: dict[str, tuple[str, str]] = {
    name: (package, name)
    for package, names in (("stable_baselines3", ("SAC", "TD3", "DDPG", "PPO", "A2C", "DQN")),
                           ("sb3_contrib", ("TQC", "TRPO", "ARS", "QRDQN", "CrossQ", "RecurrentPPO", "MaskablePPO")))
    for name in names
}


_ALIASES = {k.lower(): k for k in ALGOS} | {"qr-dqn": "QRDQN", "qr_dqn": "QRDQN", "ppo_lstm": "RecurrentPPO"}


_POLICY_MODULES = {
    "stable_baselines3.sac.policies": "SAC",
    "stable_baselines3.td3.policies": "TD3",
    "stable_baselines3.ddpg.policies": "DDPG",
    "stable_baselines3.dqn.policies": "DQN",
    "stable_baselines3.common.policies": "on-policy",
    "sb3_contrib.tqc.policies": "TQC",
    "sb3_contrib.qrdqn.policies": "QRDQN",
    "sb3_contrib.ars.policies": "ARS",
    "sb3_contrib.crossq.policies": "CrossQ",
    "sb3_contrib.common.recurrent.policies": "RecurrentPPO",
    "sb3_contrib.common.maskable.policies": "MaskablePPO",
    "sb3_contrib.trpo.policies": "on-policy",
    "sb3_contrib.ppo_recurrent.policies": "RecurrentPPO",
    "sb3_contrib.ppo_mask.policies": "MaskablePPO",
    "roa_gym.drq": "SAC",  # SAC-DrQ / distilled pixel agents: SB3 SAC with roa_gym's DrQ policy
}


def canonical_algo(name: str) -> str:
    """``"sac"`` / ``"qr-dqn"`` / ``"ppo_lstm"`` -> ``"SAC"`` / ``"QRDQN"`` / ``"RecurrentPPO"``.

    Raises:
        PolicyLoadError: a name outside SB3 / sb3-contrib.
    """
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise PolicyLoadError(
            f"expected an SB3 / sb3-contrib algorithm ({', '.join(ALGOS)}), actual value: {name!r}; "
            "fix the algorithm name, or load the policy as a module:callable"
        )
    return _ALIASES[key]


def _zip_end_ok(path: pathlib.Path) -> bool:
    """Whether the zip's end-of-central-directory record ends the file (a truncated SB3 zip can still open:
    zipfile then finds the record of a torch archive stored inside it)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 65557))
        tail = f.read()
    pos = tail.rfind(b"PK\x05\x06")
    if pos < 0 or pos + 22 > len(tail):
        return False
    comment = int.from_bytes(tail[pos + 20 : pos + 22], "little")
    return pos + 22 + comment == len(tail)


def read_zip_data(path: pathlib.Path) -> dict:
    """The parsed ``data`` JSON of an SB3 zip, with clear errors for missing / corrupt / truncated files."""
    if not path.exists():
        raise PolicyLoadError(f"expected an SB3 checkpoint at {path}, actual value: no such file; check the path")
    try:
        if not _zip_end_ok(path):
            raise zipfile.BadZipFile("no end-of-archive record at the end of the file")
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            if bad is not None:
                raise PolicyLoadError(
                    f"expected an intact SB3 .zip, actual value: {path} has a corrupt member {bad!r}; "
                    "download or copy the checkpoint again"
                )
            if "data" not in archive.namelist():
                raise PolicyLoadError(
                    f"expected an SB3 .zip with a 'data' entry, actual value: {path} holds "
                    f"{archive.namelist()[:6]}; save the model with model.save()"
                )
            raw = archive.read("data")
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        if isinstance(e, PolicyLoadError):
            raise
        raise PolicyLoadError(
            f"expected an SB3 .zip checkpoint, actual value: {path} is not a readable zip "
            f"(corrupt or truncated: {e}); download or copy the checkpoint again"
        ) from None
    try:
        data = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PolicyLoadError(
            f"expected JSON in the 'data' entry of {path}, actual value: unparsable ({e}); "
            "download or copy the checkpoint again"
        ) from None
    if not isinstance(data, dict):
        raise PolicyLoadError(f"expected a JSON object in the 'data' entry of {path}, actual value: {type(data)}")
    return data


def _policy_class_name(data: dict) -> tuple[str, str]:
    item = data.get("policy_class")
    if not isinstance(item, dict) or ":serialized:" not in item:
        return "", ""
    try:
        globs = pickle_globals(base64.b64decode(item[":serialized:"]))
    except (ValueError, TypeError):
        globs = []
    if globs:
        return globs[-1]
    return str(item.get("__module__", "")), ""


def detect_algo(data: dict, hint: str | None = None, where: str = "") -> str:
    """The algorithm of a checkpoint, from its ``data`` JSON (see the module docstring).

    Args:
        data: parsed ``data`` entry of the zip.
        hint: algorithm named by a run folder or agent bundle; used to choose between algorithms that share a
            policy class, and checked against the checkpoint otherwise.
        where: file name for error messages.

    Raises:
        PolicyLoadError: the policy class is not from SB3 / sb3-contrib, or contradicts ``hint``.
    """
    module, name = _policy_class_name(data)
    family = _POLICY_MODULES.get(module)
    if family is None:
        raise PolicyLoadError(
            f"expected an SB3 / sb3-contrib policy class in {where or 'the checkpoint'}, actual value: "
            f"{module}.{name} (unknown algorithm); load it as a module:callable or a TorchScript agent bundle"
        )
    hinted = canonical_algo(hint) if hint else None
    if family == "on-policy":
        if hinted in ("PPO", "A2C", "TRPO"):
            return hinted
        if "cg_damping" in data or "cg_max_steps" in data:
            algo = "TRPO"
        elif "clip_range" in data or "n_epochs" in data:
            algo = "PPO"
        else:
            algo = "A2C"
    elif family in ("TD3", "DDPG"):
        if hinted in ("TD3", "DDPG"):
            return hinted
        ddpg = data.get("policy_delay") == 1 and float(data.get("target_noise_clip", 0.5) or 0.0) == 0.0
        algo = "DDPG" if ddpg else "TD3"
    else:
        algo = family
    if hinted is not None and hinted != algo:
        raise PolicyLoadError(
            f"expected a {hinted} checkpoint (as named by its folder / agent.toml), actual value: {where} holds a "
            f"{algo} policy ({module}.{name}); fix the algorithm name"
        )
    return algo


def slim_sb3_zip(src: str | pathlib.Path, dst: str | pathlib.Path, *, drop_critic: bool = False) -> dict:
    """Write a smaller copy of an SB3 zip that acts the same: optimizer moments dropped, entries deflated.

    ``drop_critic``: also zero the critic's Q heads and the whole target critic of an actor-critic policy (SAC,
    TD3: ``critic.qf*``, ``critic_target.*``), which ``predict`` never reads; their shapes stay, so SB3's strict
    loader takes the file, and zeros deflate to almost nothing. The critic's feature extractor is kept: a
    SAC-DrQ actor reads the critic's encoder. The copy acts the same and can no longer be trained on.

    ``*.optimizer.pth`` / ``*_optimizer.pth`` keep their ``param_groups`` (SB3's loader restores every optimizer
    and needs them) and lose their ``state`` (Adam's moments: needed to go on training, never to act); every entry
    is written deflated (SB3 stores them uncompressed; the ``data`` entry's pickled spaces shrink most). The
    policy weights are untouched, so ``predict`` gives the same bits (tests/test_agents.py). Returns the sizes
    in bytes, ``{"before": ..., "after": ...}``.
    """
    import io

    import torch

    src, dst = pathlib.Path(src), pathlib.Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"expected a destination other than the source, actual value: {dst}; write a new file")
    with zipfile.ZipFile(src) as zin:
        entries = [(i.filename, zin.read(i.filename)) for i in zin.infolist()]
    tmp = dst.with_name(dst.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zout:
        for name, blob in entries:
            if name.endswith("optimizer.pth"):
                state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
                buf = io.BytesIO()
                torch.save({"state": {}, "param_groups": state["param_groups"]}, buf)
                blob = buf.getvalue()
            elif drop_critic and name == "policy.pth":
                sd = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
                sd = {k: (torch.zeros_like(v) if k.startswith(("critic.qf", "critic_target.")) else v)
                      for k, v in sd.items()}
                buf = io.BytesIO()
                torch.save(sd, buf)
                blob = buf.getvalue()
            zout.writestr(name, blob)
    tmp.replace(dst)
    return {"before": src.stat().st_size, "after": dst.stat().st_size}
