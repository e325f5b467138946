"""Replay data D of PO4NCPA: every transition (s_t, a_t, o_{t+1}) ever collected.

Frames are stored once: an episode of T steps adds T + 2 images (o_{-1}, o_0, ..., o_T) and T
transitions that point into the frame store, so a transition costs one image instead of four.
Each transition also carries its bootstrap multiplicity for every ensemble member (Poisson(1)
draws: the online form of a bootstrap resample with replacement), used as per-member weights in
the dynamics loss.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class _Grow:
    """A numpy array that grows along axis 0 by doubling (amortised O(1) append)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any, capacity: int = 1024):
        self.data = np.zeros((capacity, *shape), dtype=dtype)
        self.n = 0

    def extend(self, rows: np.ndarray) -> np.ndarray:
        k = len(rows)
        if self.n + k > len(self.data):
            new = np.zeros((max(2 * len(self.data), self.n + k), *self.data.shape[1:]),
                           dtype=self.data.dtype)
            new[: self.n] = self.data[: self.n]
            self.data = new
        self.data[self.n: self.n + k] = rows
        start = self.n
        self.n += k
        return np.arange(start, self.n)

    def view(self) -> np.ndarray:
        return self.data[: self.n]

    def set(self, rows: np.ndarray) -> None:
        self.data = np.array(rows, copy=True)
        self.n = len(rows)
        if self.n == 0:
            self.data = np.zeros((16, *rows.shape[1:]), dtype=rows.dtype)


class ReplayBuffer:
    """Transitions ((o_t, o_{t-1}, a_{t-1}), a_t, o_{t+1}) with per-member bootstrap weights."""

    def __init__(self, image_shape: tuple[int, int], action_dim: int, n_members: int,
                 capacity: int | None = None, bootstrap: bool = True, latent_dim: int = 0):
        self.image_shape = tuple(int(s) for s in image_shape)
        self.action_dim = int(action_dim)
        self.n_members = int(n_members)
        self.capacity = capacity
        self.bootstrap = bool(bootstrap)
        self.frames = _Grow(self.image_shape, np.float32)
        # per transition: indices of o_{t-1}, o_t, o_{t+1} in `frames`
        self.index = _Grow((3,), np.int64)
        self.prev_action = _Grow((self.action_dim,), np.float32)
        self.action = _Grow((self.action_dim,), np.float32)
        self.weights = _Grow((self.n_members,), np.uint8)
        # Optional per-transition model state (the optics model's fitted latent z_t, and the DM
        # position d_t in action units), written by the agent after each episode.
        self.latent_dim = int(latent_dim)
        self.latent = _Grow((self.latent_dim,), np.float32)
        self.position = _Grow((self.action_dim if self.latent_dim else 0,), np.float32)
        self.num_episodes = 0

    def __len__(self) -> int:
        return self.index.n

    # ------------------------------------------------------------------------------- writing
    def add_episode(self, first_images: np.ndarray, next_frames: np.ndarray,
                    prev_actions: np.ndarray, actions: np.ndarray,
                    rng: np.random.Generator) -> None:
        """Store one episode.

        ``first_images`` (2, H, W) = (o_0, o_{-1}) from the first observation of the episode;
        ``next_frames`` (T, H, W) = o_1..o_T; ``prev_actions`` (T, N) = a_{-1}..a_{T-2} as seen in the
        observations; ``actions`` (T, N) = a_0..a_{T-1} as clipped to the action space.
        """
        T = len(actions)
        if T == 0:
            return
        if next_frames.shape != (T, *self.image_shape):
            raise ValueError(f"next_frames has shape {next_frames.shape}, expected {(T, *self.image_shape)}")
        seq = np.concatenate([first_images[::-1], next_frames], axis=0).astype(np.float32)  # o_{-1}..o_T
        ids = self.frames.extend(seq)
        idx = np.stack([ids[0:T], ids[1:T + 1], ids[2:T + 2]], axis=1)
        self.index.extend(idx)
        self.prev_action.extend(np.asarray(prev_actions, np.float32))
        self.action.extend(np.asarray(actions, np.float32))
        if self.bootstrap:
            w = np.minimum(rng.poisson(1.0, size=(T, self.n_members)), 255).astype(np.uint8)
        else:
            w = np.ones((T, self.n_members), np.uint8)
        self.weights.extend(w)
        if self.latent_dim:
            self.latent.extend(np.zeros((T, self.latent_dim), np.float32))
            self.position.extend(np.zeros((T, self.action_dim), np.float32))
        self.num_episodes += 1
        if self.capacity is not None and len(self) > self.capacity * 1.1:
            self._drop_oldest(len(self) - self.capacity)

    def _drop_oldest(self, k: int) -> None:
        keep = slice(k, None)
        index = self.index.view()[keep]
        first = int(index.min())
        self.frames.set(self.frames.view()[first:])
        self.index.set(index - first)
        self.prev_action.set(self.prev_action.view()[keep])
        self.action.set(self.action.view()[keep])
        self.weights.set(self.weights.view()[keep])
        if self.latent_dim:
            self.latent.set(self.latent.view()[keep])
            self.position.set(self.position.view()[keep])

    # ------------------------------------------------------------------------------- sampling
    def sample(self, batch_size: int, rng: np.random.Generator, recent: int | None = None
               ) -> np.ndarray:
        """Uniform indices of ``batch_size`` transitions (with replacement), from the whole
        buffer or from its ``recent`` newest transitions."""
        if len(self) == 0:
            raise RuntimeError("the replay buffer is empty")
        low = 0 if recent is None else max(len(self) - int(recent), 0)
        return rng.integers(low, len(self), size=batch_size)

    def states(self, idx: np.ndarray, device: torch.device | str = "cpu"
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """States s_t = ((o_t, o_{t-1}), a_{t-1}) of the transitions ``idx``."""
        ix = self.index.data[idx]
        frames = self.frames.data
        images = np.stack([frames[ix[:, 1]], frames[ix[:, 0]]], axis=1)
        return (torch.from_numpy(images).to(device),
                torch.from_numpy(self.prev_action.data[idx]).to(device))

    def transitions(self, idx: np.ndarray, device: torch.device | str = "cpu"
                    ) -> dict[str, torch.Tensor]:
        """Everything the dynamics loss needs for the transitions ``idx``."""
        images, prev_action = self.states(idx, device)
        ix = self.index.data[idx]
        return {
            "images": images,
            "prev_action": prev_action,
            "action": torch.from_numpy(self.action.data[idx]).to(device),
            "next_image": torch.from_numpy(self.frames.data[ix[:, 2]]).to(device),
            "weights": torch.from_numpy(self.weights.data[idx].astype(np.float32)).to(device),
        }

    def set_latent(self, idx: np.ndarray, latent: np.ndarray, position: np.ndarray) -> None:
        self.latent.data[idx] = latent
        self.position.data[idx] = position

    def model_states(self, idx: np.ndarray, device: torch.device | str = "cpu"
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The stored model latents z_t and DM positions d_t of the transitions ``idx``."""
        return (torch.from_numpy(self.latent.data[idx]).to(device),
                torch.from_numpy(self.position.data[idx]).to(device))

    # ------------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Plain tensors and ints (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "image_shape": list(self.image_shape), "action_dim": self.action_dim,
            "n_members": self.n_members, "capacity": self.capacity, "bootstrap": self.bootstrap,
            "num_episodes": self.num_episodes,
            "frames": torch.from_numpy(self.frames.view().copy()),
            "index": torch.from_numpy(self.index.view().copy()),
            "prev_action": torch.from_numpy(self.prev_action.view().copy()),
            "action": torch.from_numpy(self.action.view().copy()),
            "weights": torch.from_numpy(self.weights.view().copy()),
            "latent_dim": self.latent_dim,
            "latent": torch.from_numpy(self.latent.view().copy()),
            "position": torch.from_numpy(self.position.view().copy()),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> "ReplayBuffer":
        buf = cls(tuple(state["image_shape"]), state["action_dim"], state["n_members"],
                  state["capacity"], state["bootstrap"], state.get("latent_dim", 0))
        buf.frames.set(state["frames"].numpy())
        buf.index.set(state["index"].numpy())
        buf.prev_action.set(state["prev_action"].numpy())
        buf.action.set(state["action"].numpy())
        buf.weights.set(state["weights"].numpy())
        if buf.latent_dim:
            buf.latent.set(state["latent"].numpy())
            buf.position.set(state["position"].numpy())
        buf.num_episodes = int(state["num_episodes"])
        return buf

    def nbytes(self) -> int:
        return sum(a.view().nbytes for a in (self.frames, self.index, self.prev_action,
                                              self.action, self.weights, self.latent,
                                              self.position))
