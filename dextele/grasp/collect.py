"""Logging ``(theta1 commanded, theta2 measured, F measured)`` from randomised episodes (``grasp collect``).

Each episode places a random catalog object (one in eight episodes: none, so free-air motion is in the
data too) with the trial randomisation, ramps the operator's closing posture like a trial, then every
``hold_s`` draws a new command per finger a random amount ``U(-0.1, 0.55)`` rad beyond its measured angle
(passed through the safety filter, as in a trial) and holds it. Every control cycle is one sample: the
command sent and the angles and forces the hand reports (with sensor noise) one control period later, once
that command has acted -- the causal pairing ``F(k+1) = M(theta1(k), theta2(k+1))`` a policy uses.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from dextele.grasp.hand import GraspHand, grasp_hand
from dextele.grasp.objects import Catalog
from dextele.grasp.safety import SafetyFilter
from dextele.grasp.sim import TIMESTEP_S, HandSim
from dextele.grasp.trial import TrialConfig, operator_command, sample_setup


def collect_force_data(catalog: Catalog, episodes: int, seed: int = 0, episode_s: float = 2.4,
                       hold_s: float = 0.24, config: TrialConfig = TrialConfig(),
                       hand: Optional[GraspHand] = None) -> dict[str, np.ndarray]:
    """Run ``episodes`` randomised episodes of ``hand`` (default: :func:`~dextele.grasp.hand.grasp_hand`)
    and log every control cycle.

    Returns:
        ``theta1``, ``theta2``, ``force`` [N, A] ([rad], [rad], [g]), ``episode`` [N] (int), and the hand:
        ``actuators`` [A] (str) and ``hand`` (str, :attr:`GraspHand.name`).
    """
    rng = np.random.default_rng(seed)
    grasp = hand if hand is not None else grasp_hand()
    hand = grasp.spec(config.control_dt)
    names = catalog.names()
    n_sub = int(round(config.control_dt / TIMESTEP_S))
    n_cycles = int(round(episode_s / config.control_dt))
    hold_cycles = max(1, int(round(hold_s / config.control_dt)))
    out = {k: [] for k in ("theta1", "theta2", "force", "episode")}
    for ep in range(episodes):
        oid = names[ep % len(names)]
        setup = sample_setup(catalog, oid, int(rng.integers(2**31)), config, hand=grasp)
        obj = None if rng.random() < 1 / 8 else catalog.get(oid)
        sim = HandSim(obj, setup.placement, setup.force_noise_g, setup.angle_noise_rad, seed=setup.noise_seed,
                      hand=grasp)
        sim.reset(grasp.open_pose(setup.operator_posture))
        safety = SafetyFilter(hand)
        safety.reset(sim.command)
        command = sim.command.copy()
        for k in range(n_cycles):
            t = k * config.control_dt
            theta2, force = sim.read()
            if t < config.close_s:
                proposal = operator_command(setup, t, config)
            elif k % hold_cycles == 0:
                proposal = np.where(hand.grip, theta2 + rng.uniform(-0.1, 0.55, hand.n), command)
            else:
                proposal = command
            command = safety.filter(proposal, theta2, force)
            sim.step(command, 0.0, n_sub)
            # one sample = the command and what the hand reports after it acted for one control period
            # (the reading taken at the start of a cycle still shows the previous cycle's command)
            theta2_after, force_after = sim.read()
            out["theta1"].append(command.copy())
            out["theta2"].append(theta2_after)
            out["force"].append(force_after)
            out["episode"].append(ep)
        sim.close()
    data = {k: np.asarray(v) for k, v in out.items()}
    return {**data, "actuators": np.array(grasp.actuators), "hand": np.array(grasp.name)}
