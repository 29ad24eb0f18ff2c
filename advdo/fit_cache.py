"""Stage-1 fits kept across training epochs: each record's candidate adversaries are fitted once per run.

Adversarial training attacks every training batch, and every attack starts from the bounded dense fit
of each candidate adversary's history (`advdo.reconstruct`, 3-5 % of a Rob-ours step). The fit is a
deterministic function of the observed history, so from the second epoch on it is wasted work. The cache
is keyed by (scene, current frame, agent id); training scenes may be turned by a random angle
(`data.train_rotation_deg`), and the fit's controls (acceleration, curvature) do not change under a
rotation of the frame, so an entry stores the fit in the frame it was first made in, and a hit rotates
only the states (position and heading) by the angle between the stored and the current heading.

A hit is trusted only if the stored history, rotated by that angle, matches the current one within
`MATCH_TOL` metres: an augmented or otherwise changed history (adversarial + augmentation regimes) is
fitted anew, never served a stale fit. The fits served are those of the first epoch's orientation, i.e.
valid fits (within `FIT_TOL` of the current observations, since distances do not change), not bit for
bit the fits the rotated history would get (the fit's Adam steps are not rotation invariant).
"""

from __future__ import annotations

import torch
from torch import Tensor

from advdo.dynamics import wrap_angle
from data.batch import rotate_points

MATCH_TOL = 1e-3  # metres; rotation round-off is ~1e-6 m
FRAME_BITS, AGENT_BITS = 20, 24


class FitCache:
    """Fits by (scene, frame, agent id): `lookup` then `insert` the misses (module docstring)."""

    def __init__(self) -> None:
        self.scene_ids: dict[str, int] = {}
        self.keys = torch.zeros(0, dtype=torch.long)  # sorted
        self.hist = torch.zeros(0, 0, 2)  # [E, H, 2] the history the fit was made for
        self.heading = torch.zeros(0)  # [E] its current-frame heading
        self.states = torch.zeros(0, 0, 4)  # [E, J, 4]
        self.controls = torch.zeros(0, 0, 2)  # [E, J-1, 2]
        self.fit_error = torch.zeros(0)
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self.keys)

    def query_keys(self, scene_name: list[str], frame: Tensor, agent_id: Tensor, rows: Tensor) -> Tensor:
        """int64 keys [M] of agents `agent_id` [M] in scenes rows [M] (indices into scene_name / frame)."""
        ids = torch.tensor(
            [self.scene_ids.setdefault(name, len(self.scene_ids)) for name in scene_name], dtype=torch.long
        )
        frame, agent_id = frame.cpu().long(), agent_id.cpu().long()
        if (frame >= 1 << FRAME_BITS).any() or (agent_id >= 1 << AGENT_BITS).any() or (agent_id < 0).any():
            raise ValueError("FitCache: frame or agent id out of the key's range")
        rows = rows.cpu()
        return (ids[rows] << (FRAME_BITS + AGENT_BITS)) | (frame[rows] << AGENT_BITS) | agent_id

    def lookup(self, keys: Tensor, hist: Tensor, heading: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(hit [M] bool, states [M, J, 4], controls [M, J-1, 2], fit_error [M]) for candidates with
        `keys` [M], current histories `hist` [M, H, 2] and current-frame headings `heading` [M]; rows
        that miss hold zeros."""
        m, device = len(keys), hist.device
        if not len(self.keys):
            self.misses += m
            return torch.zeros(m, dtype=torch.bool, device=device), None, None, None
        pos = torch.searchsorted(self.keys, keys).clamp(max=len(self.keys) - 1)
        found = self.keys[pos] == keys
        pos, found = pos.to(device), found.to(device)
        angle = wrap_angle(heading - self.heading.to(device)[pos])
        stored = rotate_points(self.hist.to(device)[pos], angle[:, None])
        hit = found & ((stored - hist).norm(dim=-1).amax(-1) <= MATCH_TOL)
        states = self.states.to(device)[pos].clone()
        states[..., :2] = rotate_points(states[..., :2], angle[:, None])
        states[..., 2] = states[..., 2] + angle[:, None]
        self.hits += int(hit.sum())
        self.misses += m - int(hit.sum())
        return hit, states, self.controls.to(device)[pos], self.fit_error.to(device)[pos]

    def insert(
        self, keys: Tensor, hist: Tensor, heading: Tensor, states: Tensor, controls: Tensor, fit: Tensor
    ) -> None:
        """Store fits; a key already present (a changed history under the same key) is replaced."""
        if not len(keys):
            return
        keep = ~torch.isin(self.keys, keys)
        cpu = [t.detach().cpu() for t in (hist, heading, states, controls, fit)]
        if not len(self.keys):
            self.hist, self.heading, self.states, self.controls, self.fit_error = cpu
            merged = keys.clone()
        else:
            old = (self.hist, self.heading, self.states, self.controls, self.fit_error)
            self.hist, self.heading, self.states, self.controls, self.fit_error = (
                torch.cat([o[keep], n]) for o, n in zip(old, cpu, strict=True)
            )
            merged = torch.cat([self.keys[keep], keys])
        order = torch.argsort(merged)
        self.keys = merged[order]
        self.hist, self.heading, self.states, self.controls, self.fit_error = (
            t[order] for t in (self.hist, self.heading, self.states, self.controls, self.fit_error)
        )
