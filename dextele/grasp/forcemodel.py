"""Force models ``M(theta1, theta2) -> F``: the random forest of the paper and a smooth one for CasADi.

Both are fitted to logged ``(theta1 commanded [A], theta2 measured [A], F measured [A])`` samples of a hand
with A actuators (``dextele grasp collect``) and saved together in one file (``dextele grasp fit``); a
robot's ``hand_model.force_model`` names the file its policies use by default.

* :class:`RFForceModel` -- one scikit-learn ``RandomForestRegressor`` per actuator on that actuator's
  ``[theta1_i, theta2_i, theta1_i - theta2_i]`` (the difference is what a position servo's force follows;
  giving it to the forest explicitly lets axis-aligned splits follow it), stored as flat node arrays.
  Piecewise constant in its inputs.
* :class:`SmoothForceModel` -- per actuator ``F = a * s * softplus((theta1 - theta2 - b) / s)``, three
  parameters per actuator fitted by least squares; the same formula evaluates on numpy arrays and on
  CasADi symbols.

The file is a pickle of plain containers and numpy arrays, read with a restricted unpickler
(:func:`load_force_models`): any other class or callable in it -- the way a pickle runs code -- is refused
before it is called, so a ``--model`` file from anywhere cannot execute anything. The file is at most
:data:`MAX_MODEL_BYTES` and every array is checked before use.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from dextele.errors import InputError, require
from dextele.io import NUMPY_BUFFER_GLOBALS, DisallowedGlobal, atomic_write_bytes, unpickle_allowed

FORMAT = "dextele-force-model-v2"
MAX_MODEL_BYTES = 256 * 1024 * 1024
"""Largest force-model file read [bytes] (the built-in one is 1.4 MB)."""
MAX_TREE_DEPTH = 256
"""Deepest forest accepted (``predict`` descends this many levels)."""



class ForceModelError(InputError):
    """A force-model file or data set is unusable."""


def features(theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """Per-actuator forest features ``[theta1_i, theta2_i, theta1_i - theta2_i]``.

    Each actuator's reading is its own servo's torque, so its forest sees only its own command and angle
    (the difference is what a position servo's force follows; giving it explicitly lets axis-aligned splits
    follow it).

    Args:
        theta1: [B, A] commands [rad].
        theta2: [B, A] or [A] measured angles [rad].

    Returns:
        [A, B, 3] features per actuator.
    """
    theta1 = np.atleast_2d(np.asarray(theta1, dtype=float))
    theta2 = np.broadcast_to(np.asarray(theta2, dtype=float), theta1.shape)
    return np.stack([theta1, theta2, theta1 - theta2], axis=-1).transpose(1, 0, 2)


class RFForceModel:
    """The random-forest force model: one forest per actuator on that actuator's own features.

    Because actuator ``i``'s prediction depends only on ``theta1_i`` (at the measured ``theta2``), the
    model's Jacobian in ``theta1`` is diagonal: one batched call evaluates every finger at its own shifted
    command (what ``mpc-rf``'s finite differences use).

    The fitted scikit-learn trees are flattened into arrays (all trees of all actuators side by side) and
    evaluated by a vectorised descent -- the same leaves and values as ``RandomForestRegressor.predict``,
    without its per-call overhead, and a model file that does not depend on scikit-learn's pickles.

    Args:
        nodes: ``feature`` [K] int, ``threshold`` [K], ``left`` [K] int, ``right`` [K] int, ``value`` [K]:
            every node of every tree (a leaf points to itself and has threshold +inf); ``roots`` [A, T]
            int: each actuator's tree roots; ``depth``: the deepest tree's depth.
    """

    def __init__(self, nodes: dict[str, Any]):
        self.feature = np.asarray(nodes["feature"], dtype=np.intp)
        self.threshold = np.asarray(nodes["threshold"], dtype=float)
        self.left = np.asarray(nodes["left"], dtype=np.intp)
        self.right = np.asarray(nodes["right"], dtype=np.intp)
        self.value = np.asarray(nodes["value"], dtype=float)
        self.roots = np.asarray(nodes["roots"], dtype=np.intp)
        self.depth = int(nodes["depth"])

    @property
    def n_actuators(self) -> int:
        """Actuators A the model predicts."""
        return self.roots.shape[0]

    @property
    def n_trees(self) -> int:
        """Trees per actuator."""
        return self.roots.shape[1]

    def arrays(self) -> dict[str, Any]:
        """The flat node arrays (what :meth:`ForceModels.save` stores), compactly typed."""
        return {"feature": self.feature.astype(np.int8), "threshold": self.threshold.astype(np.float32),
                "left": self.left.astype(np.int32), "right": self.right.astype(np.int32),
                "value": self.value.astype(np.float32), "roots": self.roots.astype(np.int32), "depth": self.depth}

    @classmethod
    def fit(cls, theta1: np.ndarray, theta2: np.ndarray, force: np.ndarray, *, n_trees: int = 8,
            max_depth: int = 10, min_samples_leaf: int = 5, seed: int = 0) -> "RFForceModel":
        """Fit one ``RandomForestRegressor`` per actuator to samples ``[N, A]`` each, then flatten them."""
        ensemble = require("sklearn.ensemble", "grasp")
        x = features(theta1, theta2)
        parts = {k: [] for k in ("feature", "threshold", "left", "right", "value")}
        roots = np.zeros((force.shape[1], n_trees), dtype=np.intp)
        offset, depth = 0, 0
        for i in range(force.shape[1]):
            forest = ensemble.RandomForestRegressor(n_estimators=n_trees, max_depth=max_depth,
                                                    min_samples_leaf=min_samples_leaf, n_jobs=1,
                                                    random_state=seed + i).fit(x[i], force[:, i])
            for t, est in enumerate(forest.estimators_):
                tree = est.tree_
                n = tree.node_count
                own = np.arange(n)
                leaf = tree.children_left < 0
                parts["feature"].append(np.where(leaf, 0, tree.feature))
                parts["threshold"].append(np.where(leaf, np.inf, tree.threshold))
                parts["left"].append(offset + np.where(leaf, own, tree.children_left))
                parts["right"].append(offset + np.where(leaf, own, tree.children_right))
                parts["value"].append(tree.value[:, 0, 0])
                roots[i, t] = offset
                offset += n
                depth = max(depth, tree.max_depth)
        nodes = {k: np.concatenate(v) for k, v in parts.items()}
        return cls({**nodes, "roots": roots, "depth": depth})

    def predict(self, theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
        """Predicted readings [B, A] [g] for commands ``theta1`` [B, A] at measured angles ``theta2`` [A]."""
        x = features(theta1, theta2)                                   # [A, B, 3]
        n_act, batch, _ = x.shape
        node = np.broadcast_to(self.roots[:, :, None], (n_act, self.n_trees, batch)).copy()   # [A, T, B]
        act = np.arange(n_act)[:, None, None]
        row = np.arange(batch)[None, None, :]
        for _ in range(self.depth):
            go_left = x[act, row, self.feature[node]] <= self.threshold[node]
            node = np.where(go_left, self.left[node], self.right[node])
        return self.value[node].mean(axis=1).T


@dataclass
class SmoothForceModel:
    """Per actuator ``F = a * s * softplus((theta1 - theta2 - b) / s)`` [g].

    Attributes:
        a: [A] slope far beyond contact [g/rad].
        b: [A] offset of the knee [rad].
        s: [A] width of the knee [rad].
    """

    a: np.ndarray
    b: np.ndarray
    s: np.ndarray

    @classmethod
    def fit(cls, theta1: np.ndarray, theta2: np.ndarray, force: np.ndarray) -> "SmoothForceModel":
        """Least-squares fit per actuator to samples ``[N, A]`` each."""
        optimize = require("scipy.optimize", "grasp")
        u_all = theta1 - theta2
        n = u_all.shape[1]
        a, b, s = np.zeros(n), np.zeros(n), np.zeros(n)
        for i in range(n):
            u, f = u_all[:, i], force[:, i]

            def residual(p, u=u, f=f):
                return _softplus_np(u, *p) - f

            slope = max(np.polyfit(u[f > 0.2 * f.max()], f[f > 0.2 * f.max()], 1)[0], 1.0) if f.max() > 0 else 1.0
            fit = optimize.least_squares(residual, x0=[slope, 0.0, 0.02],
                                         bounds=([0.0, -0.5, 1e-3], [np.inf, 0.5, 0.5]), loss="soft_l1",
                                         f_scale=20.0)
            a[i], b[i], s[i] = fit.x
        return cls(a, b, s)

    def predict(self, theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
        """Predicted readings [B, A] [g]."""
        theta1 = np.atleast_2d(theta1)
        return _softplus_np(theta1 - theta2, self.a, self.b, self.s)

    def casadi(self, theta1, theta2, index: int):
        """The formula for actuator ``index`` on CasADi symbols (or numbers)."""
        ca = require("casadi", "grasp")
        a, b, s = float(self.a[index]), float(self.b[index]), float(self.s[index])
        z = (theta1 - theta2 - b) / s
        return a * s * (ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z))))


def _softplus_np(u, a, b, s):
    z = (u - b) / s
    return a * s * (np.maximum(z, 0) + np.log1p(np.exp(-np.abs(z))))


@dataclass
class ForceModels:
    """Both force models and how they were made.

    Attributes:
        rf: The random forest.
        smooth: The smooth model.
        meta: ``command`` that produced the file, ``r2`` held out per actuator for each model, sample
            counts, library versions.
    """

    rf: RFForceModel
    smooth: SmoothForceModel
    meta: dict[str, Any] = field(default_factory=dict)

    def save(self, path: Path | str) -> None:
        """Write to ``path`` atomically: a protocol-5 pickle of dicts, lists, numbers, strings and numpy
        arrays, what :func:`load_force_models` accepts."""
        blob = {"format": FORMAT, "forest": self.rf.arrays(),
                "smooth": {k: getattr(self.smooth, k).tolist() for k in ("a", "b", "s")}, "meta": self.meta}
        atomic_write_bytes(path, pickle.dumps(blob, protocol=pickle.HIGHEST_PROTOCOL))


_CACHE: dict[str, ForceModels] = {}


def _read_blob(path: Path) -> Any:
    try:
        size = path.stat().st_size
        if size > MAX_MODEL_BYTES:
            raise ForceModelError(f"{path}: {size} bytes, more than the {MAX_MODEL_BYTES} accepted for a "
                                  "force-model file")
        data = path.read_bytes()
    except OSError as exc:
        raise ForceModelError(f"{path}: cannot read the force model: {exc.strerror}") from None
    try:
        return unpickle_allowed(data, NUMPY_BUFFER_GLOBALS)  # protocol-5 numpy arrays and plain values only
    except DisallowedGlobal as exc:
        raise ForceModelError(f"{path}: not a DexTele force-model file (it refers to {exc}; only numpy arrays "
                              "and plain values are accepted)") from None
    except Exception as exc:  # a broken or hostile pickle fails in many ways; every one is this error
        reason = str(exc).splitlines()[0] if str(exc) else ""
        raise ForceModelError(f"{path}: not a DexTele force-model file ({type(exc).__name__}: {reason[:200]})"
                              ) from None


def _array(path: Path, field: str, value: Any, kinds: str, ndim: int) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype.kind not in kinds or value.ndim != ndim or value.size == 0:
        got = (f"{value.dtype} array of shape {list(value.shape)}" if isinstance(value, np.ndarray)
               else type(value).__name__)
        raise ForceModelError(f"{path}: {field}: {got}; expected a non-empty {ndim}-D "
                              f"{'integer' if kinds == 'iu' else 'float'} array")
    return value


def _checked_forest(path: Path, forest: Any) -> RFForceModel:
    """The forest of a model file, its node arrays checked to be consistent (so ``predict`` stays in bounds)."""
    if not isinstance(forest, dict):
        raise ForceModelError(f"{path}: forest: {type(forest).__name__}; expected a mapping of node arrays")
    missing = [k for k in ("feature", "threshold", "left", "right", "value", "roots", "depth") if k not in forest]
    if missing:
        raise ForceModelError(f"{path}: forest: missing {', '.join(missing)}")
    nodes = {k: _array(path, f"forest.{k}", forest[k], "iu" if k in ("feature", "left", "right") else "f", 1)
             for k in ("feature", "threshold", "left", "right", "value")}
    roots = _array(path, "forest.roots", forest["roots"], "iu", 2)
    n = len(nodes["feature"])
    for k, v in nodes.items():
        if len(v) != n:
            raise ForceModelError(f"{path}: forest.{k}: {len(v)} nodes; expected {n} like forest.feature")
    for k, v, hi in (("feature", nodes["feature"], 3), ("left", nodes["left"], n), ("right", nodes["right"], n),
                     ("roots", roots, n)):
        if v.min() < 0 or v.max() >= hi:
            raise ForceModelError(f"{path}: forest.{k}: values {v.min()}..{v.max()}; expected 0..{hi - 1}")
    if np.isnan(nodes["threshold"]).any() or not np.isfinite(nodes["value"]).all():
        raise ForceModelError(f"{path}: forest: NaN thresholds or non-finite values; expected finite numbers")
    depth = forest["depth"]
    if isinstance(depth, bool) or not isinstance(depth, int) or not 0 <= depth <= MAX_TREE_DEPTH:
        raise ForceModelError(f"{path}: forest.depth: {depth!r}; expected an integer in 0..{MAX_TREE_DEPTH}")
    return RFForceModel({**nodes, "roots": roots, "depth": depth})


def _checked_smooth(path: Path, smooth: Any, n: int) -> SmoothForceModel:
    if not isinstance(smooth, dict) or any(k not in smooth for k in ("a", "b", "s")):
        raise ForceModelError(f"{path}: smooth: expected a mapping with a, b, s ({n} numbers each)")
    params = []
    for k in ("a", "b", "s"):
        try:
            value = np.asarray(smooth[k], dtype=float)
        except (TypeError, ValueError):
            value = np.empty(0)
        if value.shape != (n,) or not np.isfinite(value).all() or (k == "s" and (value <= 0).any()):
            raise ForceModelError(f"{path}: smooth.{k}: expected {n} finite numbers (one per actuator of "
                                  f"forest.roots){' > 0' if k == 's' else ''}")
        params.append(value)
    return SmoothForceModel(*params)


def load_force_models(path: Optional[Path | str] = None, hand=None) -> ForceModels:
    """Read a force-model file; cached per path.

    Only dicts, lists, numbers, strings and numpy arrays are unpickled (a pickle naming any other class or
    function is refused unexecuted), the file is at most :data:`MAX_MODEL_BYTES`, and the forest's node
    arrays are checked to index each other in bounds.

    Args:
        path: The file (None: the hand's own, ``hand.force_model``).
        hand: The :class:`~dextele.grasp.policy.HandSpec` the model is for: its actuator count must match.

    Raises:
        ForceModelError: no file is given and the hand has none, or the file is missing, too large, not a
            DexTele force-model file, inconsistent (naming the field), or made for another number of actuators.
    """
    if path is None and hand is not None:
        path = hand.force_model
    if path is None:
        who = hand.name if hand is not None else "the hand"
        raise ForceModelError(f"{who}: no force model: its robot.yaml declares no hand_model.force_model; fit "
                              f"one (dextele grasp collect --robot R -o data.npz, then dextele grasp fit data.npz "
                              f"-o FILE) and name it there, or pass --model FILE")
    path = Path(path)
    key = str(path.resolve())
    if key not in _CACHE:
        blob = _read_blob(path)
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise ForceModelError(f"{path}: format: expected {FORMAT!r}")
        meta = blob.get("meta", {})
        forest = _checked_forest(path, blob.get("forest"))
        _CACHE[key] = ForceModels(forest, _checked_smooth(path, blob.get("smooth"), forest.n_actuators),
                                  meta if isinstance(meta, dict) else {})
    models = _CACHE[key]
    if hand is not None and models.rf.n_actuators != hand.n:
        raise ForceModelError(f"{path}: forest.roots: a model of {models.rf.n_actuators} actuators; {hand.name} has "
                              f"{hand.n} ({', '.join(hand.actuators)}); expected a model fitted for this hand")
    return models


def r2_per_actuator(y_true: np.ndarray, y_pred: np.ndarray) -> list[float]:
    """Coefficient of determination per column of ``[N, A]`` arrays."""
    ss_res = ((y_true - y_pred) ** 2).sum(axis=0)
    ss_tot = ((y_true - y_true.mean(axis=0)) ** 2).sum(axis=0)
    return [float(1.0 - r / t) if t > 0 else float("nan") for r, t in zip(ss_res, ss_tot)]


def fit_force_models(data: dict[str, np.ndarray], *, holdout: float = 0.2, seed: int = 0,
                     n_trees: int = 8, max_depth: int = 10, command: str = "") -> ForceModels:
    """Fit both models with a held-out split by episode.

    Args:
        data: ``theta1``, ``theta2``, ``force`` [N, A] and ``episode`` [N] (from ``grasp collect``), and
            optionally ``actuators`` [A] and ``hand`` (stored in ``meta``).
        holdout: Fraction of episodes held out for R².
        seed: Split and forest seed.
        n_trees: Trees in the forest.
        max_depth: Depth limit of each tree.
        command: The command line that made the file (stored in ``meta``).

    Returns:
        The models; ``meta["r2"]`` holds held-out R² per actuator for ``rf`` and ``smooth``.
    """
    for key in ("theta1", "theta2", "force", "episode"):
        if key not in data:
            raise ForceModelError(f"force data: missing array {key!r}")
    theta1, theta2, force, episode = (np.asarray(data[k]) for k in ("theta1", "theta2", "force", "episode"))
    if theta1.ndim != 2 or theta2.shape != theta1.shape or force.shape != theta1.shape:
        raise ForceModelError(f"force data: theta1/theta2/force: expected [N, A] each, got "
                              f"{theta1.shape}, {theta2.shape}, {force.shape}")
    rng = np.random.default_rng(seed)
    episodes = np.unique(episode)
    test_eps = rng.choice(episodes, size=max(1, int(round(holdout * len(episodes)))), replace=False)
    test = np.isin(episode, test_eps)
    train = ~test
    rf = RFForceModel.fit(theta1[train], theta2[train], force[train], n_trees=n_trees, max_depth=max_depth,
                          seed=seed)
    smooth = SmoothForceModel.fit(theta1[train], theta2[train], force[train])
    r2 = {"rf": r2_per_actuator(force[test], rf.predict(theta1[test], theta2[test])),
          "smooth": r2_per_actuator(force[test], smooth.predict(theta1[test], theta2[test]))}
    import sklearn

    names = [str(a) for a in np.ravel(data["actuators"])] if "actuators" in data else \
        [f"actuator{i}" for i in range(theta1.shape[1])]
    if len(names) != theta1.shape[1]:
        raise ForceModelError(f"force data: actuators: {len(names)} names for {theta1.shape[1]} columns; expected "
                              f"one per column")
    meta = {"command": command, "r2": r2, "n_train": int(train.sum()), "n_test": int(test.sum()),
            "episodes": int(len(episodes)), "n_trees": n_trees, "max_depth": max_depth,
            "sklearn": sklearn.__version__, "actuators": names,
            "hand": str(data["hand"]) if "hand" in data else ""}
    return ForceModels(rf, smooth, meta)
