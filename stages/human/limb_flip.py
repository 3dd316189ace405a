"""Depth flips of an upper arm: the other arm that projects to the same 2D keypoints.

A monocular keypoint fit cannot tell an upper arm swung toward the camera from one swung away: the elbow
may sit at either of the two points of its camera ray that lie at the upper arm's length from the shoulder.
The fit's two minima have nearly the same energy (1-8 % apart on the synthetic "carry a box with both
hands" scenes), and the fit can land in the backward one: 2 of the 24 benchmark + held-out scenes' holding
arms did, their wrists 19 and 26 cm too far back, and the object placed at those hands with them
(docs/departures.md, "Held hands in front; phantom insides in the collision SDF").

:func:`front_flip` builds the flipped arm (camera frame, the camera at the origin):
  - the elbow E moves to the other point E' of its ray at |E - S| from the shoulder S;
  - the wrist moves to the point of its ray at |W - E| from E' that lies further to the body's front;
  - a short inverse kinematics on the shoulder and elbow rotations reaches both points.
The fit then decides, with the caption's say (``FitConfig.front_hands``).
"""

from __future__ import annotations

import torch

from stages.core.body import BodyModel, BodyParams
from stages.core.rotations import axis_angle_to_matrix


def points_on_ray(ray_point: torch.Tensor, centre: torch.Tensor, length: float) -> list[torch.Tensor]:
    """The points (3,) of the camera ray through ``ray_point`` (3,) at ``length`` from ``centre`` (3,), nearest
    first; [] when the ray misses that sphere, [p] when it touches it.  The camera is at the origin."""
    u = ray_point / ray_point.norm().clamp_min(1e-9)
    b = float(u @ centre)
    disc = b * b - float(centre @ centre) + length * length
    if disc < 0:
        return []
    if disc == 0:
        return [b * u]
    r = disc**0.5
    return [t * u for t in (b - r, b + r) if t > 0]


def front_depth(params: BodyParams, point: torch.Tensor) -> float:
    """How far ``point`` (3,) world lies to the front of the body (metres along the body's facing, -z at rest)."""
    R = axis_angle_to_matrix(params.global_orient.detach())
    return float(-(R.T @ (point - params.transl.detach()))[2])


def _joints(body: BodyModel, params: BodyParams) -> torch.Tensor:
    with torch.no_grad():
        return body.forward(params, vertices=False).joints


def front_flip(body: BodyModel, params: BodyParams, side: str, ik_steps: int = 80,
               lr: float = 0.05) -> tuple[BodyParams, float] | None:
    """(params with ``side``'s ("left" | "right") upper arm flipped in depth, how far its elbow moved to the
    body's front in metres), or None when a ray misses (no flipped arm projects like this one)."""
    s, e, w = (body.joint_index(f"{side}_{n}") for n in ("shoulder", "elbow", "wrist"))
    j = _joints(body, params)
    S, E, W = j[s], j[e], j[w]
    elbows = [p for p in points_on_ray(E, S, float((E - S).norm())) if float((p - E).norm()) > 1e-4]
    if not elbows:
        return None
    E2 = elbows[0]
    wrists = points_on_ray(W, E2, float((W - E).norm()))
    if not wrists:
        return None
    W2 = max(wrists, key=lambda p: front_depth(params, p))
    out = _reach(body, params, [(e, E2), (w, W2)], [s, e], ik_steps, lr)
    return out, front_depth(params, E2) - front_depth(params, E)


def _reach(body: BodyModel, params: BodyParams, targets: list[tuple[int, torch.Tensor]], rows: list[int],
           steps: int, lr: float) -> BodyParams:
    """``params`` with the pose ``rows`` moved (Adam) so the joints of ``targets`` reach their points (3,)."""
    idx = torch.tensor(rows)
    base = params.pose.detach().clone()
    var = base[idx].clone().requires_grad_(True)
    trial = params.detach().clone()
    opt = torch.optim.Adam([var], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        trial.pose = base.index_put((idx,), var)
        joints = body.forward(trial, vertices=False).joints
        loss = sum(((joints[i] - t) ** 2).sum() for i, t in targets)
        loss.backward()
        opt.step()
    out = params.detach().clone()
    out.pose = base.index_put((idx,), var.detach())
    return out
