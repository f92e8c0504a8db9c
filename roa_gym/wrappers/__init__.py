"""Wrappers that make any supported env resettable to a state, with pixel observations and stacking.

Typical stack (what :meth:`roa_gym.tasks.Task.make_env` builds for a pixel task)::

    env = gym.make(env_id, render_mode="rgb_array")
    env = ResetToState(env)                      # innermost: writes x0, recomputes the observation
    env = ActionRepeat(env, 4)                   # optional ([env] action_repeat): hold each action 4 steps
    env = PixelObservation(env, 84, 84, "hwc")   # observation = render at x0
    env = FrameStack(env, 3, padding="reset")    # refilled from x0 on every reset
    obs, info = env.reset(options={"state": x0})
    env.get_wrapper_attr("get_state")()          # == x0 (angles wrapped)
"""

from roa_gym.wrappers.action_repeat import ActionRepeat
from roa_gym.wrappers.adapters import (
    ClassicControlAdapter,
    DmControlAdapter,
    MujocoAdapter,
    ProtocolAdapter,
    StateAdapter,
    adapter_for,
)
from roa_gym.wrappers.pixels import (
    FlattenDictObservation,
    FrameStack,
    PixelObservation,
    find_mujoco_model,
    fit_offscreen_buffer,
    pixel_wrapper,
    set_offsamples,
    set_reflection,
    set_shadowsize,
)
from roa_gym.wrappers.reset_to_state import (
    ResetToState,
    box_sampler,
    near_equilibrium_sampler,
    resolve_spec,
    step_neutral,
)

__all__ = [
    "ResetToState", "ActionRepeat", "PixelObservation", "FrameStack", "FlattenDictObservation",
    "box_sampler", "near_equilibrium_sampler", "resolve_spec", "step_neutral",
    "set_shadowsize", "set_offsamples", "set_reflection", "fit_offscreen_buffer", "find_mujoco_model", "pixel_wrapper",
    "adapter_for",
    "StateAdapter",
    "ProtocolAdapter",
    "DmControlAdapter",
    "MujocoAdapter", "ClassicControlAdapter",
]
