"""``MotionLibrary``: many clips as device tensors with batched, interpolated lookup and adaptive sampling."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from physiflow.motion.clip import MotionClip
from physiflow.robot.conventions import pack_state


def _sign_continuous(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``[T, ..., 4]`` with signs flipped so that neighbouring frames have a positive dot product."""
    dots = (quat[1:] * quat[:-1]).sum(-1, keepdims=True)
    signs = np.concatenate([np.ones_like(dots[:1]), np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)])
    return quat * signs


class MotionLibrary:
    """Frames of many clips concatenated into tensors on ``device``.

    :meth:`lookup` interpolates reference frames for N environments at once (each env its own clip
    and time); :meth:`sample` draws ``(clip, time)`` pairs uniformly or weighted by where a policy
    fails (:meth:`record_outcomes`), in bins of ``bin_seconds`` of each clip.

    Args:
        clips: the clips (any fps each).
        device: where the tensors live.
        dtype: floating dtype of the tensors.
        bin_seconds: length of the time bins of adaptive sampling.
        with_bodies: also store body positions/orientations (``[F, 30, 3]``, ``[F, 30, 4]``) for lookup.
    """

    def __init__(self, clips: Sequence[MotionClip], *, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, bin_seconds: float = 1.0, with_bodies: bool = True):
        if not clips:
            raise ValueError("MotionLibrary needs at least one clip")
        self.clips = list(clips)
        self.device, self.dtype, self.with_bodies = torch.device(device), dtype, with_bodies
        self.bin_seconds = bin_seconds
        frames = torch.tensor([c.num_frames for c in clips])
        self.clip_frames = frames.to(self.device)
        self.clip_start = (torch.cumsum(frames, 0) - frames).to(self.device)
        self.clip_fps = torch.tensor([c.fps for c in clips], dtype=torch.float64, device=self.device)
        self.clip_duration = torch.tensor([c.duration for c in clips], dtype=torch.float64, device=self.device)
        self.names = [c.name for c in clips]
        self.frames = self._stack_frames()
        bins = [max(1, int(np.ceil(c.duration / bin_seconds))) for c in clips]
        self.bins_per_clip = torch.tensor(bins, device=self.device)
        self.first_bin = torch.cumsum(self.bins_per_clip, 0) - self.bins_per_clip
        self.bin_clip = torch.repeat_interleave(torch.arange(len(clips)), torch.tensor(bins)).to(self.device)
        self.bin_index = torch.cat([torch.arange(n) for n in bins]).to(self.device)
        self.failure_floor = 0.1
        self.bin_failure = torch.zeros(len(self.bin_clip), dtype=torch.float64, device=self.device)
        self.clip_weights = torch.ones(len(clips), dtype=torch.float64, device=self.device)
        self.clip_group: torch.Tensor | None = None  # set_clip_groups: each group's share of the samples

    def _stack_frames(self) -> dict[str, torch.Tensor]:
        fields = {
            "root_pos": [c.root_pos for c in self.clips],
            "root_quat": [_sign_continuous(c.root_quat) for c in self.clips],
            "joint_pos": [c.joint_pos for c in self.clips],
            "joint_vel": [c.joint_vel for c in self.clips],
            "root_lin_vel": [c.root_lin_vel for c in self.clips],
            "root_ang_vel": [c.root_ang_vel for c in self.clips],
        }
        if self.with_bodies:
            fields["body_pos"] = [c.body_pos for c in self.clips]
            fields["body_quat"] = [_sign_continuous(c.body_quat) for c in self.clips]
        return {k: torch.as_tensor(np.concatenate(v), dtype=self.dtype, device=self.device) for k, v in fields.items()}

    def __len__(self) -> int:
        return len(self.clips)

    @property
    def num_frames(self) -> int:
        return int(self.clip_frames.sum())

    # ----------------------------------------------------------------- lookup
    def lookup(self, clip_ids: torch.Tensor, times: torch.Tensor, *, keys: Sequence[str] | None = None) -> TensorDict:
        """Reference frames of clips ``clip_ids [N]`` at ``times [N]`` (s), interpolated: a TensorDict [N].

        Keys: ``root_pos``, ``root_quat`` (normalised lerp of neighbouring frames, within 1e-4 rad of
        slerp), ``joint_pos``, ``joint_vel``, ``root_lin_vel``,
        ``root_ang_vel``, ``state`` (38-d), with bodies ``body_pos`` and ``body_quat``, and ``in_range``:
        ``False`` where the time lay outside ``[0, duration]`` and the frame was held at the clip's end.
        ``times`` may have extra trailing dimensions (e.g. ``[N, K]`` for K future offsets). ``keys``
        restricts the output to those entries (cheaper, e.g. ``("state",)`` for future frames).
        """
        wanted = self._frame_keys(keys)
        clip_ids = clip_ids.to(self.device)
        times = times.to(self.device, torch.float64)
        while clip_ids.dim() < times.dim():
            clip_ids = clip_ids.unsqueeze(-1)
        clip_ids = clip_ids.expand_as(times)
        duration = self.clip_duration[clip_ids]
        in_range = (times >= -1e-9) & (times <= duration + 1e-9)
        position = times.clamp(min=0.0).minimum(duration) * self.clip_fps[clip_ids]
        lo = position.floor().long().minimum(self.clip_frames[clip_ids] - 1)
        hi = (lo + 1).minimum(self.clip_frames[clip_ids] - 1)
        weight = (position - lo).to(self.dtype)
        start = self.clip_start[clip_ids]
        ia, ib, w = (start + lo).reshape(-1), (start + hi).reshape(-1), weight.reshape(-1)
        out = {}
        for key in wanted:
            frames = self.frames[key]
            a, b = frames.index_select(0, ia), frames.index_select(0, ib)
            value = torch.lerp(a, b, w.reshape(-1, *([1] * (a.dim() - 1))))
            if key.endswith("quat"):  # neighbouring frames share a hemisphere: normalised lerp ~ slerp
                value = value * torch.rsqrt((value * value).sum(-1, keepdim=True))
            out[key] = value
        if keys is None or "state" in keys:
            out["state"] = pack_state(out["root_pos"], out["root_quat"], out["joint_pos"])
            out = out if keys is None else {k: out[k] for k in keys}
        result = TensorDict(out, batch_size=[w.shape[0]]).reshape(times.shape)
        result["in_range"] = in_range
        return result

    def _frame_keys(self, keys: Sequence[str] | None) -> list[str]:
        if keys is None:
            return list(self.frames)
        known = [*self.frames, "state"]
        unknown = [k for k in keys if k not in known]
        if unknown:
            raise KeyError(f"unknown lookup keys {unknown}; available: {known}")
        needed = set(keys) | ({"root_pos", "root_quat", "joint_pos"} if "state" in keys else set())
        return [k for k in self.frames if k in needed]

    # ----------------------------------------------------------------- sampling
    def sample(self, n: int, *, adaptive: bool = True, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(clip_ids [n], times [n])``: a time bin drawn by weight, then a uniform time inside it.

        A bin's weight is its clip's weight shared among the clip's bins, times
        ``failure_floor + failure rate`` of the bin with ``adaptive`` (uniform until outcomes are recorded); with
        groups (:meth:`set_clip_groups`) each group's bins then share an equal part (:meth:`bin_weights`).
        """
        weights = self.bin_weights(adaptive=adaptive).cpu()
        picks = torch.multinomial(weights, n, replacement=True, generator=generator).to(self.device)
        clip_ids = self.bin_clip[picks]
        u = torch.rand(n, generator=generator, dtype=torch.float64).to(self.device)
        start = self.bin_index[picks] * self.bin_seconds
        stop = torch.minimum(start + self.bin_seconds, self.clip_duration[clip_ids])
        return clip_ids, start + u * (stop - start)

    def bin_weights(self, *, adaptive: bool = True) -> torch.Tensor:
        """``[bins]`` the relative weight :meth:`sample` draws each time bin with (see there and
        :meth:`set_clip_groups`)."""
        weights = self.clip_weights[self.bin_clip] / self.bins_per_clip[self.bin_clip]
        if adaptive:
            weights = weights * (self.failure_floor + self.bin_failure)
        if self.clip_group is not None:  # each group its equal share; adaptive only within a group
            group = self.clip_group[self.bin_clip]
            totals = torch.zeros(int(group.max()) + 1, dtype=weights.dtype, device=weights.device)
            weights = weights / totals.index_add_(0, group, weights)[group]
        return weights

    def set_clip_weights(self, weights: Sequence[float] | torch.Tensor) -> None:
        """Relative sampling weight of each clip (non-negative, not all zero)."""
        weights = torch.as_tensor(weights, dtype=torch.float64, device=self.device)
        if weights.shape != (len(self.clips),) or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"clip weights must be {len(self.clips)} non-negative numbers, not all zero")
        self.clip_weights = weights

    def set_clip_groups(self, groups: Sequence[str] | None) -> None:
        """Give each group of clips (one name per clip, e.g. its task) an equal share of :meth:`sample`'s draws,
        however many clips and bins it has; the clip weights and the failure rates then weigh bins within a
        group only. ``None``: no groups (every bin weighed against every other)."""
        if groups is None:
            self.clip_group = None
            return
        if len(groups) != len(self.clips):
            raise ValueError(f"groups: one name per clip ({len(self.clips)}), got {len(groups)}")
        names = sorted(set(groups))
        self.clip_group = torch.tensor([names.index(g) for g in groups], device=self.device)

    def group_shares(self, groups: Sequence[str], *, adaptive: bool = True) -> dict[str, float]:
        """The share of :meth:`sample`'s draws that falls on each group of ``groups`` (one name per clip)."""
        weights = self.bin_weights(adaptive=adaptive).cpu()
        per_clip = torch.zeros(len(self.clips), dtype=weights.dtype).index_add_(0, self.bin_clip.cpu(), weights)
        per_clip = per_clip / per_clip.sum()
        return {g: float(sum(per_clip[i] for i, name in enumerate(groups) if name == g)) for g in sorted(set(groups))}

    def record_outcomes(self, clip_ids: torch.Tensor, times: torch.Tensor, failed: torch.Tensor, *,
                        rate: float = 0.2) -> None:
        """Move the failure rate of the bins of ``(clip_ids, times)`` toward ``failed`` (EMA with ``rate``)."""
        clip_ids, times = clip_ids.to(self.device), times.to(self.device)
        offset = (times / self.bin_seconds).long().clamp(min=0).minimum(self.bins_per_clip[clip_ids] - 1)
        bins = self.first_bin[clip_ids] + offset
        target = failed.to(self.device, torch.float64)
        self.bin_failure.index_put_((bins,), (1 - rate) * self.bin_failure[bins] + rate * target)

    # ----------------------------------------------------------------- splits
    def split(self, val_fraction: float, *, seed: int = 0) -> tuple[MotionLibrary, MotionLibrary]:
        """Train and validation libraries with whole clips held out (at least one clip on each side)."""
        if len(self.clips) < 2 or not 0 < val_fraction < 1:
            raise ValueError("split needs at least two clips and 0 < val_fraction < 1")
        order = np.random.default_rng(seed).permutation(len(self.clips))
        n_val = min(len(self.clips) - 1, max(1, round(val_fraction * len(self.clips))))
        val, train = sorted(order[:n_val]), sorted(order[n_val:])
        return self._subset(train), self._subset(val)

    def _subset(self, ids: Sequence[int]) -> MotionLibrary:
        return MotionLibrary([self.clips[i] for i in ids], device=self.device, dtype=self.dtype,
                             bin_seconds=self.bin_seconds, with_bodies=self.with_bodies)
