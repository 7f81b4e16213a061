"""Training on human motion alone (no paired human–robot data).

Each step samples ``batch`` windows of ``window`` consecutive frames from the corpus, encodes every frame,
decodes onto the robot and minimises the method's loss (:mod:`dextele.retarget.losses`) between the
robot's FK and the human motion mapped into the robot's frame, with the dynamics term inside each window.
Adam on the encoder and decoder weights. An epoch is one pass over all windows in a seeded random order.

Deterministic: weights are initialised from ``seed`` and epoch ``e`` shuffles with ``seed + e``, so a run
resumed from its checkpoint (written atomically after every epoch, optimizer state included) continues
exactly as if it had not stopped (CPU, same thread count).
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dextele.errors import CheckpointError, InputError, MotionError
from dextele.progress import progress_bar
from dextele.retarget.checkpoint import FORMAT, kinematic_hash, load_checkpoint, save_checkpoint
from dextele.retarget.graphs import HumanGraphs, human_graphs
from dextele.retarget.losses import Targets, make_targets, robot_fingers, weighted_total
from dextele.robot.kinematics import kinematics_of


class Corpus:
    """Encoder inputs and loss targets of a set of clips, concatenated, with the valid window starts.

    ``source`` names the data in the errors (the CLI passes the files). A corpus is refused when no clip
    fills a window, and when no frame of the clips that do has a present arm (or, for a robot with
    fingers, a present hand): every pose and finger term is masked there, only the collision term is left,
    so training would report a loss of 0 and write a checkpoint that learnt nothing from the data.
    """

    def __init__(self, motions, kin, window: int, source: str = "training data"):
        graphs, targets, starts, offset, usable = [], [], [], 0, []
        fingers = bool(robot_fingers(kin.robot))
        for m in motions:
            graphs.append(human_graphs(m))
            targets.append(make_targets(m, kin))
            if m.T >= window:
                starts.append(torch.arange(offset, offset + m.T - window + 1))
                tg = targets[-1]
                present = tg.arm_valid.any() or (fingers and bool((tg.finger_valid | tg.hand_valid).any()))
                usable.append(bool(present))
            offset += m.T
        if not starts:
            longest = max((m.T for m in motions), default=0)
            raise MotionError(f"{source}: every clip is shorter than the window (longest {longest} frames, "
                              f"window {window}); expected a clip of at least {window} frames or a smaller --window")
        if not any(usable):
            part = "arm or hand" if fingers else "arm"
            raise MotionError(f"{source}: no frame has a present {part} to train on ({len(usable)} clip(s) of at "
                              f"least {window} frames, all missing it); expected motion with a tracked {part}")
        self.graphs = HumanGraphs(torch.cat([g.arm for g in graphs]), torch.cat([g.hand for g in graphs]),
                                  torch.cat([g.valid for g in graphs]))
        self.targets = Targets.cat(targets)
        self.starts = torch.cat(starts)
        self.window = window
        self.frames = offset

    def batch(self, starts: torch.Tensor):
        """Graphs and targets of the windows starting at ``starts`` [S] (S·W frames, window-major)."""
        idx = (starts[:, None] + torch.arange(self.window)[None]).reshape(-1)
        return self.graphs[idx], self.targets[idx]


def train(robot, method, motions, out: Path, epochs: int = 20, seed: int = 0, lr: float = 1e-3,
          window: int = 8, batch: int = 32, hidden: int = 64, latent: int = 32, resume: bool = False,
          encoder_from: Path | None = None, data_label: str = "", progress: bool = True,
          max_steps_per_epoch: int | None = None) -> dict:
    """Train ``method`` for ``robot`` and write the checkpoint ``out`` after every epoch.

    Args:
        robot: The robot.
        method: The method's class (a :class:`~dextele.retarget.latent.LatentRetargeter` subclass, e.g.
            ``SAGGCNRetargeter``): its architecture, loss terms and weights.
        motions: Training clips (:class:`dextele.motion.Motion`).
        out: Checkpoint path.
        epochs: Total epochs.
        seed: Random seed (initialisation and shuffling).
        lr: Adam learning rate.
        window: Frames per window (dynamics term).
        batch: Windows per step.
        hidden: Node state size.
        latent: Latent size per part.
        resume: Continue from ``out`` if it exists (same robot, method and settings).
        encoder_from: Initialise the encoder from another checkpoint (any robot, same method/config).
        data_label: What the data was (recorded in the checkpoint).
        progress: Show a progress bar (:func:`dextele.progress.progress_bar`: on a terminal's stderr only,
            not with ``--quiet``, as every command's bars); False: none.
        max_steps_per_epoch: Cap on steps per epoch (None: one pass over all windows).

    Returns:
        The final checkpoint dictionary.

    Raises:
        InputError: a setting out of range, no clip as long as ``window``, or no present arm or hand in
            the clips that are (see :class:`Corpus`).
    """
    sizes = {"epochs": epochs, "window": window, "batch": batch, "hidden": hidden, "latent": latent,
             "steps-per-epoch": 1 if max_steps_per_epoch is None else max_steps_per_epoch}
    for name, value in sizes.items():
        if value < 1:
            raise InputError(f"train: --{name}: got {value}; expected an integer >= 1")
    if not (math.isfinite(lr) and lr > 0):
        raise InputError(f"train: --lr: got {lr}; expected a finite number > 0")
    out = Path(out)
    kin = kinematics_of(robot)
    torch.manual_seed(seed)
    config = {"hidden": hidden, "latent": latent}
    encoder, decoder, loss_mod = method.build_networks(robot, config)
    weights = method.weights
    params = [*encoder.parameters(), *decoder.parameters()]
    opt = torch.optim.Adam(params, lr=lr)
    settings = {"seed": seed, "lr": lr, "window": window, "batch": batch, "data": data_label}
    history: list[float] = []
    start_epoch = 0
    if resume and out.exists():
        state = load_checkpoint(out, kin, method.name)
        old = {k: state["train"].get(k) for k in settings}
        if old != settings or state["config"] != config:
            raise CheckpointError(f"{out}: train: settings {old | state['config']} differ from this run's "
                                  f"{settings | config}; resume with the same settings or write a new file")
        encoder.load_state_dict(state["encoder"])
        decoder.load_state_dict(state["decoder"])
        if state.get("optimizer"):
            opt.load_state_dict(state["optimizer"])
        start_epoch, history = state["train"]["epoch"], list(state["train"]["history"])
    elif encoder_from is not None:
        donor = load_checkpoint(encoder_from, None, method.name)
        if donor["config"] != config:
            raise CheckpointError(f"{encoder_from}: config: {donor['config']}; expected {config} to share the encoder")
        encoder.load_state_dict(donor["encoder"])

    corpus = Corpus(motions, kin, window, data_label or "training data")
    n_steps = math.ceil(len(corpus.starts) / batch)
    if max_steps_per_epoch:
        n_steps = min(n_steps, max_steps_per_epoch)
    encoder.train()
    decoder.train()
    state = None
    total_steps = (epochs - start_epoch) * n_steps
    bars = (progress_bar(total_steps, f"train {method.name} {robot.name}", unit="step") if progress
            else contextlib.nullcontext(tqdm(disable=True)))
    with bars as bar:
        for epoch in range(start_epoch, epochs):
            gen = torch.Generator().manual_seed(seed + epoch)
            order = corpus.starts[torch.randperm(len(corpus.starts), generator=gen)]
            total = 0.0
            for s in range(n_steps):
                starts = order[s * batch:(s + 1) * batch]
                g, tg = corpus.batch(starts)
                q = decoder(encoder(g.arm, g.hand))
                terms = method.loss_terms(loss_mod, q, tg, seq=(len(starts), window))
                loss = weighted_total(terms, weights)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, 10.0)
                opt.step()
                total += float(loss.detach())
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{float(loss.detach()):.3f}")
            history.append(total / n_steps)
            state = {
                "format": FORMAT, "method": method.name, "robot": robot.name, "robot_hash": kinematic_hash(kin),
                "config": config, "encoder": encoder.state_dict(), "decoder": decoder.state_dict(),
                "train": settings | {"epoch": epoch + 1, "epochs": epochs, "frames": corpus.frames,
                                     "history": history},
                "optimizer": opt.state_dict(),
            }
            save_checkpoint(out, state)
    if state is None:  # nothing left to do: the checkpoint already holds every epoch
        state = load_checkpoint(out, kin, method.name)
    return state


def synthetic_corpus(seconds: float, seed: int, clip_seconds: float = 10.0, fps: float = 30.0, noise: float = 0.002):
    """Training clips from :func:`dextele.motion.synth.synthesize`: ``seconds`` in clips of ``clip_seconds``,
    seeds ``seed·1000 + i`` (held-out evaluation clips use seeds from 900000, see :data:`HELD_OUT_SEED`)."""
    from dextele.motion.synth import synthesize

    n = max(1, int(np.ceil(seconds / clip_seconds)))
    return [synthesize(clip_seconds, fps, seed=seed * 1000 + i, noise=noise) for i in range(n)]


HELD_OUT_SEED = 900000


def held_out_clips(n: int = 4, seconds: float = 8.0, fps: float = 30.0, noise: float = 0.002):
    """Synthetic evaluation clips never used in training (seeds from :data:`HELD_OUT_SEED`)."""
    from dextele.motion.synth import synthesize

    return [synthesize(seconds, fps, seed=HELD_OUT_SEED + i, noise=noise) for i in range(n)]
