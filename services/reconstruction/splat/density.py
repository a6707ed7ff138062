"""Adaptive density control of 3DGS: the optimised tensors with their Adam state (rows replaced
and moments remapped), the view-space gradient, clone / split / prune, and opacity reset."""

from __future__ import annotations

import math

import torch

from services.reconstruction.splat.params import SplatTrainParams
from services.renderer import Camera, GaussianSet
from services.renderer.gaussians import SH_COEFFS_BY_DEGREE, quaternion_to_matrix

# Opacity after a reset (3DGS): low enough that floaters must earn their opacity back.
RESET_OPACITY = 0.01
# A split Gaussian becomes this many children, each 1 / (0.8 * SPLIT_CHILDREN) as large.
SPLIT_CHILDREN = 2
PARAM_NAMES = ("means", "log_scales", "rotations", "opacity_logits", "sh_dc", "sh_rest")


class SplatParameters:
    """The optimised tensors (leaf tensors, SH split into dc and rest for their own learning
    rates) and their Adam optimiser; density control replaces rows and remaps Adam state."""

    def __init__(self, init: GaussianSet, params: SplatTrainParams, extent: float, device):
        k = SH_COEFFS_BY_DEGREE[params.sh_degree]
        sh = init.with_sh_degree(params.sh_degree).sh
        values = {
            "means": init.means,
            "log_scales": init.log_scales,
            "rotations": init.rotations,
            "opacity_logits": init.opacity_logits,
            "sh_dc": sh[:, :1],
            "sh_rest": sh[:, 1:k],
        }
        self.values = {
            name: t.detach().to(device=device, dtype=torch.float32).contiguous().requires_grad_()
            for name, t in values.items()
        }
        self.lrs = {
            "means": params.lr_means * extent,
            "log_scales": params.lr_log_scales,
            "rotations": params.lr_rotations,
            "opacity_logits": params.lr_opacity,
            "sh_dc": params.lr_sh_dc,
            "sh_rest": params.lr_sh_rest,
        }
        # sh_rest is (N, 0, 3) at SH degree 0: nothing to optimise.
        self.trained = [n for n in PARAM_NAMES if n != "sh_rest" or self.values[n].shape[1] > 0]
        groups = [{"params": [self.values[n]], "lr": self.lrs[n], "name": n} for n in self.trained]
        # The fused CPU/CUDA Adam kernel is ~8x faster than foreach on CPU (100k Gaussians:
        # 19 ms vs 150 ms per step); eps as in 3DGS.
        self.optimizer = torch.optim.Adam(groups, lr=0.0, eps=1e-15, fused=True)

    def __len__(self) -> int:
        return self.values["means"].shape[0]

    def gaussians(self, sh_degree: int) -> GaussianSet:
        """The set rendered at this step: SH truncated to the active degree, so the
        rasteriser neither reads nor differentiates the bands not yet trained."""
        v = self.values
        rest = v["sh_rest"][:, : SH_COEFFS_BY_DEGREE[sh_degree] - 1]
        return GaussianSet(
            v["means"], v["log_scales"], v["rotations"], v["opacity_logits"],
            torch.cat([v["sh_dc"], rest], dim=1),
        )  # fmt: skip

    def snapshot(self) -> GaussianSet:
        v = {n: t.detach() for n, t in self.values.items()}
        return GaussianSet(
            v["means"], v["log_scales"], v["rotations"], v["opacity_logits"],
            torch.cat([v["sh_dc"], v["sh_rest"]], dim=1),
        ).to("cpu")  # fmt: skip

    def set_means_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = lr

    def replace(self, new_values: dict[str, torch.Tensor], source: torch.Tensor) -> None:
        """Swap in new rows: row i of every new tensor continues old row source[i]'s Adam
        moments (source[i] = -1: a new Gaussian, zero moments, as 3DGS starts them)."""
        carried = source >= 0
        rows = source[carried]
        for group in self.optimizer.param_groups:
            old = group["params"][0]
            new = new_values[group["name"]].detach().contiguous().requires_grad_()
            state = self.optimizer.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    moment = state[key].new_zeros(new.shape)
                    moment[carried] = state[key][rows]
                    state[key] = moment
                self.optimizer.state[new] = state
            group["params"][0] = new
            self.values[group["name"]] = new
        for name in PARAM_NAMES:
            if name not in self.trained:
                self.values[name] = new_values[name].detach().contiguous().requires_grad_()

    def reset_opacity(self, value: float) -> None:
        """Clamp every peak opacity to at most `value` and forget its Adam moments."""
        logits = self.values["opacity_logits"].detach()
        cap = math.log(value / (1.0 - value))
        new = dict(self.values)
        new["opacity_logits"] = torch.minimum(logits, torch.full_like(logits, cap))
        self.replace(new, torch.arange(len(self), device=logits.device))
        state = self.optimizer.state.get(self.values["opacity_logits"])
        if state:
            state["exp_avg"].zero_()
            state["exp_avg_sq"].zero_()


def screen_gradient_ndc(
    means: torch.Tensor, grad_means: torch.Tensor, camera: Camera
) -> torch.Tensor:
    """The view-space (2D) positional gradient of each Gaussian, recovered from its world
    mean gradient (N, 3): the mean reaches the loss through its pixel position p = pi(x)
    (plus smaller terms through the projected covariance and the SH view direction), so
    g3 ~= J^T g2 with J = dp/dx (2 x 3, from the camera Jacobian at the mean); the least-
    squares solution g2 = (J J^T)^-1 J g3 inverts it exactly when only the position term
    acts. Returned (N, 2) in NDC units (pixel gradient x (W/2, H/2)), as 3DGS accumulates."""
    pose = torch.as_tensor(camera.camera_from_world, dtype=means.dtype, device=means.device)
    r = pose[:3, :3]
    p = means @ r.T + pose[:3, 3]
    z = p[:, 2:3].clamp_min(1e-6)
    # Rows of J: du/dx = fx/z (r0 - x/z r2), dv/dx = fy/z (r1 - y/z r2).
    ju = (camera.fx / z) * (r[0] - (p[:, 0:1] / z) * r[2])
    jv = (camera.fy / z) * (r[1] - (p[:, 1:2] / z) * r[2])
    a, b, d = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    bu, bv = (ju * grad_means).sum(1), (jv * grad_means).sum(1)
    det = (a * d - b * b).clamp_min(1e-20)
    gu = (d * bu - b * bv) / det
    gv = (a * bv - b * bu) / det
    return torch.stack([gu * (camera.width / 2.0), gv * (camera.height / 2.0)], dim=1)


class DensityControl:
    """Adaptive density control of 3DGS: accumulate view-space gradient norms, then clone,
    split and prune at intervals, within the Gaussian budget."""

    def __init__(self, params: SplatTrainParams, extent: float, generator: torch.Generator):
        self.params = params
        self.extent = extent
        self.generator = generator
        self.grad_sum: torch.Tensor | None = None
        self.seen: torch.Tensor | None = None
        self.history: list[dict[str, int]] = []

    def reset(self, n: int, device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.seen = torch.zeros(n, device=device)

    def accumulate(self, store: SplatParameters, camera: Camera) -> None:
        means = store.values["means"]
        if self.grad_sum is None or self.grad_sum.shape[0] != len(store):
            self.reset(len(store), means.device)
        opacity_grad = store.values["opacity_logits"].grad
        if means.grad is None or opacity_grad is None:
            return
        # A Gaussian that blended into any pixel has a non-zero opacity gradient; 3DGS's
        # visibility filter (radius > 0) is not exposed by every backend.
        visible = opacity_grad != 0
        if not bool(visible.any()):
            return
        g2 = screen_gradient_ndc(means.detach()[visible], means.grad[visible], camera)
        self.grad_sum[visible] += g2.norm(dim=1)
        self.seen[visible] += 1.0

    def densify_and_prune(self, store: SplatParameters, iteration: int) -> dict[str, int]:
        p = self.params
        v = {n: t.detach() for n, t in store.values.items()}
        n = len(store)
        device = v["means"].device
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            self.reset(n, device)
        grads = self.grad_sum / self.seen.clamp_min(1.0)
        max_scale = v["log_scales"].exp().max(dim=1).values
        prune = torch.sigmoid(v["opacity_logits"]) < p.prune_opacity
        if p.opacity_reset_interval and iteration > p.opacity_reset_interval:
            prune |= max_scale > p.prune_scale_fraction * self.extent
        candidates = (grads >= p.densify_grad_threshold) & ~prune
        budget = p.max_gaussians - (n - int(prune.sum()))
        chosen = torch.nonzero(candidates).squeeze(1)
        if len(chosen) > budget:
            # Over budget: densify where the gradient is largest (stable sort: deterministic).
            order = torch.sort(grads[chosen], descending=True, stable=True).indices
            chosen = chosen[order[: max(budget, 0)]]
        small = max_scale[chosen] <= p.dense_percent * self.extent
        clone, split = chosen[small], chosen[~small]
        keep = ~prune
        keep[split] = False
        kept = torch.nonzero(keep).squeeze(1)

        # Split: children sampled from the parent Gaussian, each 1/(0.8 k) the parent's size.
        parent = split.repeat(SPLIT_CHILDREN)
        std = v["log_scales"][parent].exp()
        noise = torch.randn(std.shape, generator=self.generator, device="cpu").to(device)
        rot = quaternion_to_matrix(v["rotations"][parent])
        child_means = v["means"][parent] + (rot @ (noise * std)[..., None])[..., 0]
        child_scales = v["log_scales"][parent] - math.log(0.8 * SPLIT_CHILDREN)

        new = {}
        for name, t in v.items():
            if name == "means":
                tail = child_means
            elif name == "log_scales":
                tail = child_scales
            else:
                tail = t[parent]
            new[name] = torch.cat([t[kept], t[clone], tail], dim=0)
        fresh = torch.full((len(clone) + len(parent),), -1, dtype=torch.long, device=device)
        store.replace(new, torch.cat([kept, fresh]))
        self.reset(len(store), device)
        event = {
            "iteration": iteration,
            "cloned": len(clone),
            "split": len(split),
            "pruned": int(prune.sum()),
            "gaussians": len(store),
        }
        self.history.append(event)
        return event
