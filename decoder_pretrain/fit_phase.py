"""The grid-fitting phase of decoder pretraining: the decoder learns from grids that are being fitted.

At run time NICE-SLAM never runs the encoder: mapping optimises the grid features directly
(Adam, lr 0.1) through the frozen decoders (paper Sec. 3.4). A decoder trained only behind a
ConvONet encoder has seen encoder features, not features in the middle of such an optimisation,
and measured here it is a much slower prior than it could be (one held-out room, an early
version of the ``decoders eval`` protocol that still counted near-surface points outside the room
bound: a 400-step encoder-trained mid decoder reached 0.77 uniform IoU after 200 fitting steps,
1600 steps of this phase took it to 0.89, a random decoder 0.55).

So, after the encoder phase (:mod:`nicepipe.decoder_pretrain.train`), each level's decoder is
trained further jointly with ``slots`` feature grids, each over a crop of a training room, each
optimised exactly as at run time (vertex-aligned :class:`FeatureGrid`, N(0, 0.01²) init — fine
zero —, Adam lr 0.1, BCE on sigma(10 logit)). A slot's grid is re-initialised over a fresh crop
after ``grid_life`` of its own updates, so the decoder keeps seeing grids at every stage of a fit
(early ones matter most: mapping gets a few dozen iterations per keyframe). The slots' lifetimes
are staggered: the first grid of slot k starts at age k * grid_life / slots, so it lives that
much shorter. For the fine level a slot's grid first fits its mid grid alone with the frozen mid
decoder until its age reaches ``mid_warmup``, as mapping does (paper Sec. 3.4, staged optimisation), then mid
+ fine together while the fine decoder learns, with the same optimiser: the mid features keep
their Adam moments and the fine ones start theirs, as in run-time mapping, where one Adam spans
the stages (:func:`nicepipe.pipeline.mapping.map_window`). Because the stagger is an age, the
first grids of the slots that start at or past ``mid_warmup`` skip the warm-up (default recipe:
life 600, warm-up 200, 8 slots; slots 3-7, 1125 of the 6000 fine steps), and slots 1-2 warm up
for 125 and 50 steps; the shipped fine decoder was trained so, and later grids all warm up in
full. A fresh optimiser there would move
every converged mid feature by about its learning rate on its first step; the sparse recipe's
weights (shipped until session 7) were trained that way (``fresh_fine_optimizer``, kept so that
``pretrain --recipe sparse`` reproduces them).

With ``held_out_points`` the decoder's loss is taken on labelled points of the crop that the grid
is never fitted to: the decoder is then rewarded for what a fitted grid predicts *between* the
points it was fitted to (``decoders eval`` tests on such points), not for helping the grid
memorise them.

Measured here with ``decoders eval``'s mid figures (200-step / 800-step uniform IoU, 800-step
near-surface IoU; random decoders 0.872 / 0.916, 0.825), continuing the sparse recipe's mid
decoder (40k fitted points per crop, no held-out points: 0.940 / 0.957, 0.872): 4000 more steps
with 200k fitted points per crop 0.955 / 0.969, 0.896 (a fitted grid generalises from denser
points; with 40k the crop grid memorises them); 4000 more with grid life 200 0.956 / 0.970,
0.900; 4000 more with 100k held-out points 0.959 / 0.970, 0.901 (from the earlier weights
directly: 0.956 / 0.969, 0.897 with held-out points, 0.955 / 0.969, 0.896 without).

The phase is deterministic for a seed and checkpoints everything (decoder, optimisers, slots), so
a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from nicepipe.decoder_pretrain.data import DataConfig, RoomPool, crop_labelled_points, seeded
from nicepipe.decoder_pretrain.record import KEY_OPTIONAL
from nicepipe.errors import NicepipeError
from nicepipe.pipeline.decoders import OccupancyDecoder
from nicepipe.pipeline.grids import FeatureGrid


@dataclass(frozen=True)
class FitPhaseSettings:
    """The grid-fitting phase of one level."""

    steps: int
    """Decoder updates (one slot's grid is updated with each)."""
    slots: int = 8
    """Grids fitted at the same time (each over a crop of a room of the pool)."""
    batch: int = 10_000
    """Labelled points per step."""
    region_points: int = 40_000
    """Labelled points drawn per crop when a slot is (re)initialised."""
    grid_lr: float = 0.1
    """Adam learning rate of the grids (the run-time mapping rate)."""
    decoder_lr: float = 1e-3
    """Adam learning rate of the decoder."""
    grid_life: int = 200
    """A slot's grid is re-initialised over a new crop after this many of its updates."""
    final_lr_fraction: float = 0.05
    """The decoder learning rate decays (cosine) to this fraction of ``decoder_lr`` over the phase."""
    mid_warmup: int = 50
    """Fine level: mid-only updates of a new slot before the fine grid and decoder join."""
    near_radius: float = 0.05
    """Near-surface labelled points lie within this distance of a surface (m)."""
    fresh_fine_optimizer: bool = False
    """Fine level: give mid + fine a fresh Adam when the warm-up ends (how the weights shipped
    before held-out points were trained) instead of continuing the mid one, as mapping does."""
    held_out_points: int = 0
    """0: the decoder learns from the batch that updates the grid. > 0: each crop also gets this
    many labelled points the grid never fits, and the decoder learns from a batch of those — it
    is rewarded for what the fitted grid predicts between the fitted points, not for helping the
    grid memorise them (``decoders eval`` tests on points the fit never saw)."""
    region_points_cycle: tuple[int, ...] = field(default=(), metadata=KEY_OPTIONAL)
    """Non-empty: the crops' fitted-point counts, taken in turn (slot index + its resets), instead of
    ``region_points``, so that the decoder learns from grids fitted to sparse points (like ``decoders
    eval``'s pool) as well as dense ones (like mapping's rays); ``--recipe mixed-fine``."""


@dataclass
class Slot:
    """One grid being fitted: its crop, labelled points, grid(s) and their optimiser."""

    origin: Tensor  # (3,)
    points: Tensor  # (P, 3) world (translated)
    labels: Tensor  # (P,) float {0, 1}
    held_points: Tensor  # (Q, 3) labelled points the grid is not fitted to (Q may be 0)
    held_labels: Tensor  # (Q,)
    grids: dict[str, FeatureGrid]  # "coarse" | "middle" (+ "fine")
    optimizer: torch.optim.Adam
    age: int
    resets: int


def _generator(seed: int, *keys: int) -> torch.Generator:
    return torch.Generator().manual_seed(seeded(seed, *keys))


class FitPhase:
    """State and steps of the grid-fitting phase of ``level``.

    ``voxels``: metric voxel size per grid the level fits (coarse: {"coarse"}; middle: {"middle"};
    fine: {"middle", "fine"}); ``extent``: the crop box (m); ``middle``: the frozen mid decoder
    (fine level).
    """

    def __init__(self, level: str, decoder: OccupancyDecoder, settings: FitPhaseSettings, voxels: dict[str, float],
                 extent: tuple[float, float, float], pool: RoomPool, data: DataConfig, seed: int, level_index: int,
                 middle: OccupancyDecoder | None = None, device: torch.device | str = "cpu") -> None:
        if level == "fine" and middle is None:
            raise ValueError("the fine fitting phase needs the frozen mid decoder")
        self.level, self.decoder, self.settings, self.voxels = level, decoder, settings, voxels
        self.extent, self.pool, self.data, self.seed, self.level_index = extent, pool, data, seed, level_index
        self.middle, self.device = middle, torch.device(device)
        self.optimizer = torch.optim.Adam(decoder.parameters(), lr=settings.decoder_lr)
        self.slots = [self._new_slot(k, 0, age=(k * settings.grid_life) // settings.slots) for k in range(settings.slots)]

    # ------------------------------------------------------------------ slots
    def _new_slot(self, index: int, resets: int, age: int = 0) -> Slot:
        """A fresh grid over a fresh crop; ``age`` > 0 staggers the first lifetimes."""
        rng = np.random.default_rng([self.seed, self.level_index, 0xF17, index, resets])
        samples = self.pool.rooms[int(rng.integers(0, len(self.pool)))]
        s = self.settings
        fitted = s.region_points_cycle[(index + resets) % len(s.region_points_cycle)] if s.region_points_cycle else s.region_points
        origin, pts, occ = crop_labelled_points(samples, np.asarray(self.extent), fitted + s.held_out_points,
                                                s.near_radius, self.data, rng)
        if s.held_out_points > 0:  # a random split: both parts half uniform, half near-surface on average
            order = rng.permutation(len(pts))
            held, fitted = order[: s.held_out_points], order[s.held_out_points:]
            pts, occ, held_pts, held_occ = pts[fitted], occ[fitted], pts[held], occ[held]
        else:
            held_pts, held_occ = pts[:0], occ[:0]
        gen = _generator(self.seed, self.level_index, 0xF18, index, resets)
        o = torch.from_numpy(origin.astype(np.float32))
        bound = torch.stack([o, o + torch.tensor(self.extent, dtype=torch.float32)])
        grids = {name: FeatureGrid(bound, voxel, 32, "zero" if name == "fine" else "normal", 0.01, gen).to(self.device)
                 for name, voxel in self.voxels.items()}
        params = [g.features for g in grids.values()]

        def tensor(a: np.ndarray) -> Tensor:
            return torch.from_numpy(a.astype(np.float32)).to(self.device)

        return Slot(o.to(self.device), tensor(pts), tensor(occ), tensor(held_pts), tensor(held_occ), grids,
                    torch.optim.Adam(params, lr=s.grid_lr), age, resets)

    # ------------------------------------------------------------------ one step
    def logits(self, slot: Slot, points: Tensor, with_fine: bool) -> Tensor:
        """Logits (N,) of the level at ``points`` (N, 3) of ``slot``'s grids."""
        if self.level == "coarse":
            return self.decoder(None, slot.grids["coarse"].interpolate(points))
        if self.level == "middle":
            return self.decoder(points, slot.grids["middle"].interpolate(points))
        mid = slot.grids["middle"].interpolate(points)
        logit = self.middle(points, mid)
        if with_fine:
            logit = logit + self.decoder(points, torch.cat([mid, slot.grids["fine"].interpolate(points)], dim=1))
        return logit

    def step(self, step: int, loss_fn, project=None, regulariser=None) -> dict[str, float]:  # noqa: ANN001
        """``loss_fn(logits, labels)``; ``project(decoder)`` after each decoder update;
        ``regulariser(slot, points, generator)`` an extra loss term. One update of slot ``step % slots`` (and of the decoder unless the slot is in its
        mid-only warm-up); returns the logged values."""
        s = self.settings
        k = step % s.slots
        slot = self.slots[k]
        if slot.age >= s.grid_life:
            slot = self.slots[k] = self._new_slot(k, slot.resets + 1)
        gen = _generator(self.seed, self.level_index, 0xF19, step)
        idx = torch.randint(0, slot.points.shape[0], (s.batch,), generator=gen).to(self.device)
        points, labels = slot.points[idx], slot.labels[idx]
        warm = self.level == "fine" and slot.age < s.mid_warmup
        grid_params = [g.features for g in slot.grids.values()]
        if self.level == "fine" and slot.age == s.mid_warmup and s.fresh_fine_optimizer:
            slot.optimizer = torch.optim.Adam(grid_params, lr=s.grid_lr)
        t = step / max(1, s.steps - 1)
        for group in self.optimizer.param_groups:
            group["lr"] = s.decoder_lr * (s.final_lr_fraction + (1 - s.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * t)))
        loss = loss_fn(self.logits(slot, points, with_fine=not warm), labels)
        out = {"bce": float(loss.detach())}
        train_decoder = not warm
        slot.optimizer.zero_grad(set_to_none=True)
        self.optimizer.zero_grad(set_to_none=True)
        if train_decoder and s.held_out_points > 0:
            # the grid follows the fitted points, the decoder the held-out ones
            grid_grads = torch.autograd.grad(loss, grid_params, allow_unused=True)
            hidx = torch.randint(0, slot.held_points.shape[0], (s.batch,), generator=gen).to(self.device)
            loss = loss_fn(self.logits(slot, slot.held_points[hidx], with_fine=True), slot.held_labels[hidx])
            out["held_bce"] = float(loss.detach())
        else:
            grid_grads = None
        if train_decoder and regulariser is not None:
            reg = regulariser(slot, points, gen)
            loss = loss + reg
            out["reg"] = float(reg.detach())
        loss.backward()
        if grid_grads is not None:
            for param, grad in zip(grid_params, grid_grads):
                param.grad = grad
        slot.optimizer.step()
        if warm:
            slot.grids["fine"].features.grad = None
        if train_decoder:
            self.optimizer.step()
            if project is not None:
                project(self.decoder)
        slot.age += 1
        out["loss"] = float(loss.detach())
        out["decoder_step"] = float(train_decoder)
        return out

    @torch.no_grad()
    def slot_iou(self) -> float:
        """IoU of the slots' current fits on their own labelled points (how well grids are being
        fitted through this decoder; held-out figures come from ``nicepipe decoders eval``)."""
        inter = union = 0
        for slot in self.slots:
            warm = self.level == "fine" and slot.age < self.settings.mid_warmup
            pred = self.logits(slot, slot.points, with_fine=not warm) > 0
            truth = slot.labels > 0.5
            inter += int((pred & truth).sum())
            union += int((pred | truth).sum())
        return 1.0 if union == 0 else inter / union

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "decoder": self.decoder.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "slots": [
                {"origin": sl.origin, "age": sl.age, "resets": sl.resets,
                 "grids": {n: g.state_dict() for n, g in sl.grids.items()}, "optimizer": sl.optimizer.state_dict()}
                for sl in self.slots
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.decoder.load_state_dict(state["decoder"])
        self.optimizer.load_state_dict(state["optimizer"])
        for k, saved in enumerate(state["slots"]):
            slot = self._new_slot(k, int(saved["resets"]))  # the same crop and points: both follow from the seed
            if not torch.equal(slot.origin.cpu(), saved["origin"].cpu()):
                raise NicepipeError("fitting-phase checkpoint does not match the room pool (made by another code version, "
                                    "seed or pool); delete it to start the phase again")
            slot.age = int(saved["age"])
            for name, grid in slot.grids.items():
                grid.load_state_dict(saved["grids"][name])
            slot.optimizer.load_state_dict(saved["optimizer"])
            self.slots[k] = slot
