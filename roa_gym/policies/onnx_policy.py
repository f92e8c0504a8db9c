"""ONNX policies (``--agent policy.onnx``), run by ``onnxruntime`` on the CPU.

The graph maps a batch of observations to a batch of actions: one input (``(batch, *obs_shape)``, float32 or
float64; a fixed batch of 1 is run row by row) and its first output. The spaces come from the env (or an agent
bundle's ``[spaces]``); ``postprocess`` is the TorchScript one (:class:`~roa_gym.policies.sources.TorchModulePolicy`):
``"clip"`` to the Box bounds by default (a no-op for a graph that already squashes and rescales, as an exported SB3
SAC actor does), ``"unscale"`` for a [-1, 1] output, ``"argmax"`` for Discrete logits. Put the observation
normalisation in the graph, or declare it in an agent bundle.

onnxruntime gives no gradients: an ONNX policy is a black box, estimated with finite differences
(``grad="fd-forward"`` / ``"fd-central"``); asking for ``"autodiff"`` is refused with one line saying so.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import numpy as np

from roa_gym.errors import PolicyLoadError
from roa_gym.policies.base import Policy, describe_space, file_sha256

_POSTPROCESS = ("clip", "unscale", "argmax", "none")
_DTYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64}


def _session(blob: bytes, where: str) -> Any:
    try:
        import onnxruntime as ort
    except ImportError:
        raise PolicyLoadError(
            f"expected onnxruntime to run the ONNX policy {where}, actual value: not installed; "
            "pip install 'roa-gym[onnx]'") from None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # small actors: one thread each, as the torch policies run
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(blob, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own classes for bad protobufs / graphs
        msg = " ".join(str(e).split())[:160]
        raise PolicyLoadError(
            f"expected an ONNX model (torch.onnx.export) at {where}, actual value: onnxruntime cannot read it "
            f"({type(e).__name__}: {msg}); export the policy again, or copy the file again") from None


def _dims(shape: Any) -> list[int | None]:
    """ONNX dims as ints, None for symbolic / unknown ones."""
    return [d if isinstance(d, int) and d > 0 else None for d in (shape or [])]


class OnnxPolicy(Policy):
    """An ONNX graph behind :class:`Policy`; ``act`` is one ``InferenceSession.run`` on the batch.

    Attributes:
        input_name, output_name: the graph's input and the output used.
        fixed_batch: True where the graph was exported with a batch of 1 (rows are run one at a time).
    """

    algo = "ONNX"

    def __init__(self, path: pathlib.Path, *, postprocess: str | None = None, **kw: Any):
        from gymnasium import spaces

        super().__init__(**kw)
        self.path = pathlib.Path(path)
        self._blob = self.path.read_bytes()
        self._sess = _session(self._blob, str(self.path))
        if postprocess is None:
            postprocess = "argmax" if isinstance(self.action_space, spaces.Discrete) else "clip"
        if postprocess not in _POSTPROCESS:
            raise PolicyLoadError(f"expected action.postprocess in {_POSTPROCESS}, actual value: {postprocess!r}; "
                                  "fix agent.toml")
        if postprocess in ("clip", "unscale") and not isinstance(self.action_space, spaces.Box):
            raise PolicyLoadError(f"expected a Box action space for postprocess={postprocess!r}, actual value: "
                                  f"{describe_space(self.action_space)}; use postprocess = \"argmax\" for Discrete")
        self.postprocess = postprocess
        self._check_graph()

    # ------------------------------------------------------------------ the graph's signature
    def _check_graph(self) -> None:
        inputs, outputs = self._sess.get_inputs(), self._sess.get_outputs()
        where = str(self.path)
        if len(inputs) != 1:
            names = ", ".join(f"{i.name} {i.shape}" for i in inputs)
            raise PolicyLoadError(
                f"expected an ONNX policy with one input (the observation batch), actual value: {len(inputs)} inputs "
                f"in {where} ({names}); export a module whose forward takes the observation only")
        inp = inputs[0]
        if inp.type not in _DTYPES:
            raise PolicyLoadError(f"expected a float32 or float64 input in {where}, actual value: {inp.name!r} of type "
                                  f"{inp.type}; export with a float observation")
        self._dtype = _DTYPES[inp.type]
        dims = _dims(inp.shape)
        obs_shape = tuple(getattr(self.observation_space, "shape", None) or ())
        if self._stacker is not None:  # the graph takes the stacked frames
            obs_shape = tuple(self._stacker.stacked_shape(obs_shape))
        ok = len(dims) == len(obs_shape) + 1 and all(d is None or d == s for d, s in zip(dims[1:], obs_shape))
        if not ok:
            raise PolicyLoadError(
                f"expected an ONNX input of shape (batch, {', '.join(map(str, obs_shape))}) for the env's observations "
                f"{describe_space(self.model_observation_space)}, actual value: {inp.name!r} of shape "
                f"{list(inp.shape)} in {where}; export the actor of an agent trained on this task")
        self.input_name = inp.name
        self.fixed_batch = dims[0] == 1
        if dims[0] not in (None, 1):
            raise PolicyLoadError(f"expected a batch axis of any size (dynamic_axes) or 1 in {where}, actual value: "
                                  f"{list(inp.shape)}; export with dynamic_axes={{{inp.name!r}: {{0: 'batch'}}}}")
        out = outputs[0]
        self.output_name = out.name
        act_shape = tuple(getattr(self.action_space, "shape", None) or ())
        odims = _dims(out.shape)
        if self.postprocess in ("clip", "unscale") and odims[1:] and None not in odims[1:]:
            if math.prod(odims[1:]) != math.prod(act_shape):
                raise PolicyLoadError(
                    f"expected an ONNX output of {math.prod(act_shape)} action values per row for "
                    f"{describe_space(self.action_space)}, actual value: {out.name!r} of shape {list(out.shape)} in "
                    f"{where}; export the actor of an agent trained on this task")
        if len(outputs) > 1:
            self.notes = (*self.notes, f"onnx: output {out.name!r} used, of {[o.name for o in outputs]}")

    # ------------------------------------------------------------------ acting
    def _run(self, x: np.ndarray) -> np.ndarray:
        if self.fixed_batch and len(x) != 1:
            return np.concatenate([self._run(x[i:i + 1]) for i in range(len(x))], axis=0)
        return np.asarray(self._sess.run([self.output_name], {self.input_name: x})[0])

    def _act_model(self, obs: Any) -> np.ndarray:
        x = np.ascontiguousarray(np.asarray(obs), dtype=self._dtype)
        out = self._run(x)
        if self.postprocess == "argmax":
            return np.argmax(out, axis=-1)
        if self.postprocess == "none":
            return out
        out = out.reshape((-1, *self.action_space.shape))
        low = self.action_space.low.astype(out.dtype)
        high = self.action_space.high.astype(out.dtype)
        if self.postprocess == "unscale":
            return low + 0.5 * (out + 1.0) * (high - low)
        return np.minimum(np.maximum(out, low), high)

    def torch_act(self, obs: Any) -> Any:  # noqa: D102
        raise PolicyLoadError(
            f"expected a differentiable policy for grad='autodiff', actual value: the ONNX policy {self.source} runs "
            "through onnxruntime, which gives no gradients; use --grad fd-forward (or fd-central)")

    # ------------------------------------------------------------------ pickling (rollout workers)
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_sess", None)  # an InferenceSession does not pickle: rebuilt from the bytes
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._sess = _session(self._blob, str(self.path))


def load_onnx(path: pathlib.Path, *, card: Any = None, env_spaces: tuple = (None, None)) -> OnnxPolicy:
    """An ``.onnx`` file as a :class:`OnnxPolicy`: spaces and pipeline from the bundle card, else from the env.

    Raises:
        PolicyLoadError: missing file, not ONNX, no spaces known, more than one input, an input or output that does
            not fit the spaces.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"expected an ONNX file at {path}, actual value: no such file; check the path")
    obs_space = (card.observation_space() if card is not None else None) or env_spaces[0]
    act_space = (card.action_space() if card is not None else None) or env_spaces[1]
    if obs_space is None or act_space is None:
        raise PolicyLoadError(
            f"expected the observation and action spaces of the ONNX policy {path}, actual value: unknown (an ONNX "
            "file does not record them); pass env= (the CLI passes the task's), or ship it as an agent bundle with "
            "[spaces]")
    return OnnxPolicy(
        path,
        postprocess=card.action.get("postprocess") if card is not None else None,
        observation_space=obs_space,
        action_space=act_space,
        source=str(card.folder) if card is not None else str(path),
        sha256=file_sha256(path),
        normalizer=card.normalizer() if card is not None else None,
        frame_stack=card.frame_stack if card is not None else 1,
        frame_pad=card.frame_pad if card is not None else "zero",
        stack_axis=card.stack_axis if card is not None else -1,
        model_observation_space=None,
        card=card,
    )


__all__ = ["OnnxPolicy", "load_onnx"]
