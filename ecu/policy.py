"""The decision slot's trained policy in numpy: what the ECU runs at 5 Hz, with no torch.

Training (``ecu.learning.agents``, torch) exports the Q-network into a small ``.npz``; this module
loads it and picks the greedy action. The ECU imports neither torch nor gymnasium.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

NPZ_FORMAT = "vve-rig-mlp-v1"


class NumpyPolicy:
    """The exported MLP in numpy: ``q = W_n^T relu(... relu(W_0^T x + b_0) ...) + b_n``.

    The ``.npz`` holds ``w{i}`` (in, out) and ``b{i}`` (out,) as float32 for ``i < n_layers``, the
    observation shape, ``activation`` ("relu"), ``format`` and ``meta_json`` (task, preset, seed...).
    Inference runs in float64 on the float32 weights.
    """

    def __init__(self, weights: Sequence[tuple[np.ndarray, np.ndarray]], obs_shape: Sequence[int],
                 meta: Mapping[str, Any] | None = None) -> None:
        if not weights:
            raise ValueError("NumpyPolicy needs at least one layer")
        self.layers = [(np.ascontiguousarray(w, np.float64), np.ascontiguousarray(b, np.float64)) for w, b in weights]
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        width = self.obs_dim
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
                raise ValueError(f"layer {i}: weight {w.shape} / bias {b.shape} do not follow width {width}")
            width = w.shape[1]
        self.n_actions = width
        self.meta = dict(meta or {})
        self._hidden = self.layers[:-1]
        self._w_out, self._b_out = self.layers[-1]

    @classmethod
    def load(cls, path: Path | str) -> "NumpyPolicy":
        """Read a policy written by :meth:`DQNAgent.export`; ``ValueError`` if the file is not one."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z or str(z["format"]) != NPZ_FORMAT:
                    raise ValueError(f"{path}: not a {NPZ_FORMAT} policy file")
                if str(z["activation"]) != "relu":
                    raise ValueError(f"{path}: unsupported activation {str(z['activation'])!r}")
                n = int(z["n_layers"])
                weights = [(z[f"w{i}"], z[f"b{i}"]) for i in range(n)]
                return cls(weights, tuple(z["obs_shape"]), json.loads(str(z["meta_json"])))
        except (OSError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: cannot read the policy: {exc}") from exc
        except ValueError as exc:
            if str(exc).startswith(str(path)):
                raise
            # numpy's own words ("pickled data", "allow_pickle") say nothing to a user: not an .npz
            raise ValueError(f"{path}: not a policy file (a {NPZ_FORMAT} .npz written by rig train)") from exc

    def q_values(self, obs) -> np.ndarray:
        """Q of every action: shape (n_actions,) for one observation, (N, n_actions) for a stack of N."""
        x = np.asarray(obs, np.float64)
        single = x.size == self.obs_dim
        x = x.reshape(1 if single else -1, self.obs_dim)
        for w, b in self._hidden:
            x = x @ w
            x += b
            np.maximum(x, 0.0, out=x)
        q = x @ self._w_out
        q += self._b_out
        return q[0] if single else q

    def greedy_action(self, obs) -> int:
        """argmax_a Q(obs, a) for one observation (any shape with obs_dim elements)."""
        x = np.asarray(obs, np.float64).reshape(self.obs_dim)   # 1-D: the cheapest path for one decision
        for w, b in self._hidden:
            x = x.dot(w)
            x += b
            np.maximum(x, 0.0, out=x)
        return int((x.dot(self._w_out) + self._b_out).argmax())

    def act(self, obs) -> int:
        """The ECU's call: :meth:`greedy_action`, refusing a non-finite observation (``ValueError``)."""
        x = np.asarray(obs, np.float64)
        if x.size != self.obs_dim or not np.isfinite(x).all():
            raise ValueError(f"policy observation must be {self.obs_dim} finite numbers, got shape {x.shape}")
        return self.greedy_action(x)
