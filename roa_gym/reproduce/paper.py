"""What the paper says and the protocols it fixes: the experiments' names, titles, quoted claims and constants."""

from __future__ import annotations

import math
from typing import Any

#: The experiments, in the order they run (and appear in the table).
EXPERIMENTS = ("yin-l2", "yin-scaled", "pendulum-pixels", "cartpole-balance", "cartpole-double", "cubic",
               "cubic-10000", "convergence")

PAPER_REF = "Havens, Keivan, Seiler, Dullerud, Hu, L4DC 2022"

#: The paper's number or claim per experiment (quoted; its section and figure).
PAPER: dict[str, dict[str, str]] = {
    "yin-l2": {
        "claim": "PGD ball (C = I) and PGD ellipse of the LMI's shape are both larger than the LMI inner estimate: "
                 "they \"subsume the LMI estimate with a volume several times larger\" (figure only, no number)",
        "source": "Experiments, Inverted-Pendulum: the pendulum figure, left"},
    "yin-scaled": {
        "claim": "searched scalings give l1 and linf sets that \"significantly improve on the spherical and ellipsoid "
                 "estimates, especially in the case of the l1 norm\" (figure only, no number)",
        "source": "Appendix, Alternative Norm Projections: its figure"},
    "pendulum-pixels": {
        "claim": "SAC (DrQ architecture) from two 84x84 RGB frames \"performs similarly to the state-feedback case and "
                 "has a similar true ROA\"; \"very similar ROA estimates\" (figure only, no number)",
        "source": "Experiments, Inverted-Pendulum: the pendulum figure, right"},
    "cartpole-balance": {
        "claim": "r_hat = 0.181 (state feedback), 0.283 (image-based); C = I, T = 200, delta = 0.1, finite "
                 "differences (the paper states neither the radius' units nor the state's coordinates)",
        "source": "Experiments, Cart-Pole, single link: text and figure"},
    "cartpole-double": {
        "claim": "r_hat = 0.034 (state feedback), 0.077 (image-based); same protocol, 6-D",
        "source": "Experiments, Cart-Pole, double link: text"},
    "cubic": {
        "claim": "r_hat / r* close to 1 for n = 2 ... 1000 (mean +/- std over 10 M per n up to 500, one M at 1000), "
                 "\"slight over-estimates\"; T = 100, delta = 1e-2, finite differences; n = 1000 \"within four hours\" "
                 "on a laptop",
        "source": "Experiments, Cubic Systems: text and figure"},
    "cubic-10000": {
        "claim": "not in the paper (its largest n is 1000, about 4 h)",
        "source": "Experiments, Cubic Systems"},
    "convergence": {
        "claim": "the boundary (closed-form) update converges at about the same rate for every T and faster than "
                 "PGD; PGD needs more iterations as T grows (figure only)",
        "source": "Appendix, Comparison of Convergence: its figure"},
}

TITLES = {
    "yin-l2": "Yin et al. pendulum, state feedback: PGD ball and ellipse vs the LMI inner estimate",
    "yin-scaled": "Yin pendulum: l1 / l2 / linf with a searched diagonal scaling",
    "pendulum-pixels": "Pixel pendulum (84x84 RGB, 3 frames)",
    "cartpole-balance": "Cartpole, one pole: state and pixels",
    "cartpole-double": "Cartpole, two poles",
    "cubic": "Cubic system: accuracy and cost against n",
    "cubic-10000": "Cubic system at n = 10,000",
    "convergence": "Boundary update vs PGD against T",
}

#: The paper's cartpole protocol: T in physics steps (divided by a task's action repeat), delta, norm, gradient.
CARTPOLE_T_PHYSICS = 200
CARTPOLE_DELTA = 0.1


def cartpole_horizon(task: Any) -> int:
    """The cartpole protocol's T in a task's agent steps: CARTPOLE_T_PHYSICS over its action repeat, rounded up."""
    return math.ceil(CARTPOLE_T_PHYSICS / max(1, int(task.action_repeat)))


#: The Yin protocol (the task's own): T, delta.
YIN_T, YIN_DELTA = 500, 0.1
#: The view of the Yin figures (theta, theta_dot), equal scales: the box's theta range, |theta_dot| <= 4 of its 8
#: (the true ROA is a band that runs on to the box's edge).
YIN_VIEW = ((-math.pi, math.pi), (-4.0, 4.0))
#: The cubic protocol: T, delta (the budget at n >= 500: budgets.CUBIC_LARGE).
CUBIC_T, CUBIC_DELTA = 100, 1e-2
#: The paper's CPU time at n = 1000 ("within four hours" on a laptop), for Fig. 5.
PAPER_CUBIC_1000_S = 4 * 3600.0

COLUMNS = ("experiment", "paper", "ours", "settings", "rollouts", "wall (s)", "flags")

__all__ = ["EXPERIMENTS", "PAPER_REF", "PAPER", "TITLES", "COLUMNS", "CARTPOLE_T_PHYSICS", "CARTPOLE_DELTA",
           "cartpole_horizon", "YIN_T", "YIN_DELTA", "YIN_VIEW", "CUBIC_T", "CUBIC_DELTA", "PAPER_CUBIC_1000_S"]
