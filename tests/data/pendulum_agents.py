"""Tiny agents for tests (``module:callable`` sources; tests put this folder on sys.path)."""

import torch


def constant_torque():
    """Pendulum-v1 (obs cos, sin, theta_dot): a constant torque of 1, which tips the upright pendulum over, so x_e
    fails and every estimate ends at once (radius 0)."""
    net = torch.nn.Linear(3, 1)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.fill_(1.0)
    return net
