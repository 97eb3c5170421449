"""An ensemble of reward models trained on the same labels: PEBBLE's reward (B-Pref's recipe).

Each member has its own initialisation, Adam state and minibatch order; the reward of a transition
is the members' mean, and their disagreement drives query selection (`ptrl.rl.pebble.queries`).
Training warm-starts: every feedback stage adds labels and continues from the previous weights.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ptrl.checkpoint import save_reward_model
from ptrl.data.episodes import EpisodeDataset
from ptrl.data.preferences import PreferenceSet
from ptrl.data.queries import segment_arrays
from ptrl.device import resolve_device
from ptrl.models import build_model
from ptrl.relabel import relabel
from ptrl.training.config import TrainConfig
from ptrl.training.optim import batches_per_epoch, make_optimizer, make_schedule
from ptrl.training.step import evaluate_pairs, make_pairs, optimizer_step

__all__ = ["RewardEnsemble"]

#: Actions reach the reward model clipped to ±(1 − 1e-5), as `ptrl.relabel` feeds them.
_RELABEL_CLIP = 1.0 - 1e-5


class RewardEnsemble:
    """E reward models of one kind, each with its own Adam state, trained on the same labels in
    different random orders (B-Pref); the reward is the ensemble mean."""

    def __init__(self, kind: str, model_config: Mapping[str, Any], obs_dim: int, act_dim: int, members: int,
                 segment_length: int, *, seed: int, batch_size: int = 256,
                 device: str | torch.device = "cpu") -> None:
        self.kind, self.segment_length, self.batch_size = kind, int(segment_length), int(batch_size)
        cfg = {**dict(model_config), "obs_dim": obs_dim, "act_dim": act_dim}
        if kind == "pt":
            cfg.setdefault("max_timestep", max(1000, self.segment_length))
        self.model_config = cfg
        self.train_config = TrainConfig.for_model(kind, batch_size=batch_size, progress=False)
        self.device = resolve_device(device)
        self.models = [build_model(kind, cfg, generator=torch.Generator().manual_seed(seed * 1000 + e)).to(self.device)
                       for e in range(members)]
        for m in self.models:
            m.segment_length = self.segment_length
            m.eval()  # rewards and query scores are always computed without dropout; only `train` switches
        self.optimizers = [make_optimizer(m, self.train_config) for m in self.models]
        self.trained = False

    # -------------------------------------------------------------- training
    def train(self, dataset: EpisodeDataset, prefs: PreferenceSet, epochs: int,
              rng: np.random.Generator) -> dict[str, float]:
        """`epochs` passes over all labelled pairs per member (warm start: the models keep what
        earlier stages taught them); returns the mean training loss / accuracy after training."""
        pairs, _ = make_pairs(dataset, prefs, clip_actions=self.train_config.clip_actions)
        pairs = pairs.to(self.device)
        n = len(pairs)
        nb = batches_per_epoch(n, self.batch_size)
        out: list[dict[str, float]] = []
        for model, opt in zip(self.models, self.optimizers):
            schedule = make_schedule(self.train_config, epochs, nb)
            model.train()
            count = 0
            for _ in range(epochs):
                perm = rng.permutation(n)
                for b in range(nb):
                    optimizer_step(model, opt, pairs.index(perm[b * self.batch_size:(b + 1) * self.batch_size]),
                                   schedule(count))
                    count += 1
            model.eval()
            out.append(evaluate_pairs(model, pairs))
        self.trained = True
        keys = [k for k in out[0] if isinstance(out[0][k], (int, float))]
        mean = {}
        for k in keys:  # accuracy is NaN when every label is a tie: report None, not a warning
            vals = [o[k] for o in out if o[k] is not None and np.isfinite(o[k])]
            mean[k] = float(np.mean(vals)) if vals else None
        return mean

    # -------------------------------------------------------------- rewards
    def relabel(self, dataset: EpisodeDataset) -> np.ndarray:
        """(N,) ensemble-mean `ptrl.relabel.relabel` of every transition (window H, mode "last")."""
        return np.mean([relabel(m, dataset, window=self.segment_length) for m in self.models], axis=0,
                       dtype=np.float64).astype(np.float32)

    @torch.no_grad()
    def online_reward(self, observations: np.ndarray, actions: np.ndarray) -> float:
        """Reward of the LAST step of an episode prefix (n, ds)/(n, da) with n ≤ H, as relabel
        computes it: the causal sequence of the window's real steps, timesteps 1..n, r̂ at step n."""
        dev = self.device
        obs = torch.from_numpy(np.ascontiguousarray(observations, np.float32))[None].to(dev)  # (1, n, ds)
        act = torch.from_numpy(np.clip(actions, -_RELABEL_CLIP, _RELABEL_CLIP).astype(np.float32))[None].to(dev)
        if self.kind == "mr":
            obs, act = obs[:, -1:], act[:, -1:]
            vals = [float(m(obs, act, None, None).rewards[0, -1]) for m in self.models]
        else:
            n = obs.shape[1]
            ts = torch.arange(1, n + 1, dtype=torch.int64, device=dev)[None]
            mask = torch.ones(1, n, device=dev)
            vals = [float(m(obs, act, ts, mask).rewards[0, -1]) for m in self.models]
        return float(np.mean(vals))

    @torch.no_grad()
    def segment_scores(self, dataset: EpisodeDataset, starts: np.ndarray, batch: int = 256) -> np.ndarray:
        """(E, M) segment scores ℓ(σ) of every member (what the Bradley–Terry model compares)."""
        seg = segment_arrays(dataset, starts, self.segment_length)
        clip = self.train_config.clip_actions
        dev = self.device
        obs = torch.from_numpy(np.ascontiguousarray(seg["observations"], np.float32)).to(dev)
        act = torch.from_numpy(np.clip(seg["actions"], -clip, clip).astype(np.float32)).to(dev)
        ts = torch.from_numpy(seg["timesteps"].astype(np.int64)).to(dev)
        out = np.empty((len(self.models), len(starts)))
        for e, m in enumerate(self.models):
            m.eval()
            for s in range(0, len(starts), batch):
                out[e, s:s + batch] = m(obs[s:s + batch], act[s:s + batch], ts[s:s + batch], None).score.float().cpu().numpy()
        return out

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {"models": [m.state_dict() for m in self.models], "optimizers": [o.state_dict() for o in self.optimizers],
                "trained": self.trained}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for m, s in zip(self.models, state["models"]):
            m.load_state_dict(s)
            m.eval()
        for o, s in zip(self.optimizers, state["optimizers"]):
            o.load_state_dict(s)
        self.trained = bool(state["trained"])

    def save(self, folder: Path, extra: dict[str, Any]) -> list[Path]:
        """One `ptrl.checkpoint` folder per member (loadable with `ptrl.load_reward_model`)."""
        return [save_reward_model(folder / f"member_{e}", m, {**extra, "segment_length": self.segment_length})
                for e, m in enumerate(self.models)]
