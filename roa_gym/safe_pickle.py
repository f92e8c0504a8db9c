"""Loading untrusted files without running their code: an allow-list unpickler and a safe YAML loader.

Pickles (SB3's ``data`` entries, ``vecnormalize.pkl``) are decoded by :class:`RestrictedUnpickler`, which
resolves only an allow-list of globals: numpy arrays and dtypes, gymnasium spaces (the old ``gym.spaces`` is
mapped onto ``gymnasium.spaces``), a few containers, torch activations / optimisers / devices, and classes
from SB3 and sb3-contrib policy, layer, buffer and type-alias modules. Any other global (cloudpickled
functions, ``os.system``, ``builtins.eval`` ...) raises :class:`UnsafeGlobal` before anything is called.

``config.yml`` files of the rl-zoo are read by :func:`load_zoo_yaml`: PyYAML's ``SafeLoader`` plus one
constructor for ``!!python/object/apply:collections.OrderedDict``. Every other ``!!python/...`` tag is an
error.
"""

from __future__ import annotations

import importlib
import io
import pickle
import re
from typing import Any

from roa_gym.errors import PolicyLoadError


class UnsafeGlobal(pickle.UnpicklingError):
    """A pickle refers to a global that is not on the allow-list."""

    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.module = module
        self.name = name


# Exact globals, (module, name).
_ALLOWED_EXACT = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.random._pickle", "__randomstate_ctor"),
    ("numpy.random._pickle", "__generator_ctor"),
    ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("numpy.random._common", "__pyx_unpickle_SeedSequence"),
    ("collections", "OrderedDict"),
    ("collections", "deque"),
    ("builtins", "float"),
    ("builtins", "int"),
    ("builtins", "bool"),
    ("builtins", "complex"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "object"),
    ("copyreg", "_reconstructor"),
    ("torch", "device"),
    ("stable_baselines3.common.utils", "FloatSchedule"),
    ("stable_baselines3.common.utils", "ConstantSchedule"),
    ("stable_baselines3.common.utils", "LinearSchedule"),
    ("torch", "float32"),
    ("torch", "float64"),
}
_NUMPY_CORE = re.compile(r"^numpy\.core(\.|$)")
# Modules whose *classes* may be resolved (never functions).
_CLASS_MODULES = re.compile(
    r"^("
    r"gymnasium\.spaces(\.\w+)?"
    r"|numpy\.random\.(_pcg64|_mt19937|_philox|_sfc64|_generator|mtrand|bit_generator)"
    r"|torch\.nn\.modules\.(activation|linear|conv|normalization|batchnorm|flatten|container|dropout)"
    r"|torch\.optim(\.\w+)?"
    r"|stable_baselines3(\.\w+)?\.policies"
    r"|stable_baselines3\.common\.(torch_layers|buffers|type_aliases|noise|running_mean_std|distributions)"
    r"|stable_baselines3\.common\.vec_env\.vec_normalize"
    r"|sb3_contrib(\.\w+)*\.policies"
    r"|sb3_contrib\.common\.(torch_layers|type_aliases)"
    r"|sb3_contrib\.common\.recurrent\.(buffers|type_aliases)"
    r"|roa_gym\.drq"  # roa_gym's own SAC-DrQ policy / encoder classes
    r")$"
)


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals (see the module docstring).

    Args:
        file: binary file object.
        replace: optional ``{(module, name): object}`` resolved instead of the real global (used to read
            ``vecnormalize.pkl`` into plain state holders).
        trusted: resolve any global (still mapping ``gym`` onto ``gymnasium``). Only for files you trust.
    """

    def __init__(self, file, *, replace: dict[tuple[str, str], Any] | None = None, trusted: bool = False):
        super().__init__(file)
        self._replace = replace or {}
        self._trusted = trusted

    def find_class(self, module: str, name: str) -> Any:  # noqa: D102
        if module == "gym" or module.startswith("gym."):
            module = "gymnasium" + module[3:]
        if _NUMPY_CORE.match(module):
            module = "numpy._core" + module[len("numpy.core") :]
        if (module, name) in self._replace:
            return self._replace[(module, name)]
        if self._trusted:
            return super().find_class(module, name)
        key = (module.replace("numpy._core", "numpy.core"), name)
        if key in _ALLOWED_EXACT or (module, name) in _ALLOWED_EXACT:
            return super().find_class(module, name)
        if "." not in name and _CLASS_MODULES.match(module):
            try:
                obj = getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError) as e:
                raise UnsafeGlobal(module, name) from e
            if isinstance(obj, type):
                return obj
        raise UnsafeGlobal(module, name)


def restricted_loads(data: bytes, **kwargs: Any) -> Any:
    """``pickle.loads`` through :class:`RestrictedUnpickler`."""
    return RestrictedUnpickler(io.BytesIO(data), **kwargs).load()


def pickle_globals(data: bytes) -> list[tuple[str, str]]:
    """The globals a pickle refers to, read from its opcodes without executing it."""
    import pickletools

    out: list[tuple[str, str]] = []
    strings: list[str] = []
    memo: dict[int, Any] = {}
    last: Any = None
    try:
        for op, arg, _pos in pickletools.genops(data):
            if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8", "SHORT_BINSTRING", "BINSTRING"):
                strings.append(arg)
                last = arg
            elif op.name == "MEMOIZE":
                memo[len(memo)] = last
            elif op.name in ("BINGET", "LONG_BINGET", "GET"):
                last = memo.get(int(arg))
                if isinstance(last, str):
                    strings.append(last)
            elif op.name == "GLOBAL":
                mod, _, nm = arg.partition(" ")
                out.append((mod, nm))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                out.append((strings[-2], strings[-1]))
    except Exception:  # noqa: BLE001 - malformed pickle: report what was read
        pass
    return out


# ---------------------------------------------------------------- YAML


def load_zoo_yaml(path) -> dict:
    """Read an rl-zoo ``config.yml`` / ``args.yml`` safely.

    Understands ``!!python/object/apply:collections.OrderedDict`` (a list of ``[key, value]`` pairs) and
    the plain YAML that ``SafeLoader`` reads; any other tag raises :class:`PolicyLoadError`.

    Raises:
        PolicyLoadError: a tag that would construct a Python object, or YAML that does not parse.
    """
    import yaml

    class _ZooLoader(yaml.SafeLoader):
        pass

    def _ordered_dict(loader, node):
        pairs = loader.construct_sequence(node.value[0], deep=True) if node.value else []
        try:
            return dict((k, v) for k, v in pairs)
        except (TypeError, ValueError) as e:
            raise PolicyLoadError(
                f"expected [key, value] pairs under the OrderedDict tag in {path}, actual value: {pairs!r}"
            ) from e

    _ZooLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict)
    try:
        text = open(path, encoding="utf-8").read()
        out = yaml.load(text, Loader=_ZooLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.constructor.ConstructorError as e:
        tag = getattr(e, "problem", "") or str(e)
        raise PolicyLoadError(
            f"expected only the !!python/object/apply:collections.OrderedDict tag in {path}, actual value: "
            f"{' '.join(str(tag).split())} (a tag that would run code is refused; remove it from the file)"
        ) from None
    except yaml.YAMLError as e:
        raise PolicyLoadError(
            f"expected a YAML file at {path}, actual value: unparsable ({' '.join(str(e).split())[:200]}); "
            "restore the file from its run folder"
        ) from None
    if out is None:
        return {}
    if not isinstance(out, dict):
        raise PolicyLoadError(f"expected a mapping in {path}, actual value: {type(out).__name__}; fix the file")
    return out
