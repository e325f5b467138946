"""Neural networks of PO4NCPA: the dynamics ensemble and the policy (paper Sect. 4.2, 4.3).

Dynamics member (paper Fig. 2), for images of H x W pixels (33 x 33 in ncpa_gym)::

    (o_t, o_{t-1})  -> patch conv (3x3, stride 3) -> conv s2 -> ... -> flatten -> FC  ─┐
    (a_{t-1}, a_t)  ─────────────────────────────────────────────────────────── concat -> FC
        -> reshape -> + skip -> transposed conv s2 -> + skip -> ... -> transposed patch conv
        -> + 1x1 conv(o_t, o_{t-1}) -> o_{t+1}

With 33 x 33 images the feature maps are 11 x 11 (one cell per lambda/D at 3 pixels per lambda/D)
and then 6 x 6. The patch convolution replaces a stride-1/stride-2 stem: it is several times
cheaper on a CPU and loses nothing that the bottleneck keeps.

The skips are additive (U-Net style): each decoder level adds the encoder feature map of the same
resolution, and the output adds a learned per-pixel combination of the two input images.

Two options (off by default, measured in the package README): ``multiplicative`` adds
``fc(z) * fc(a_{t-1}, a_t)`` to the joint layer (Oh et al. 2015), and ``gate_channels = K`` makes
the decoder emit K maps summed with per-pixel weights from a 1x1-conv net on (o_t, o_{t-1}), so
that a command's effect on a pixel can scale with that pixel's value.

The ensemble is evaluated as ONE batched computation: every member's parameters are stacked along
a leading member axis; convolutions of all members run as one grouped convolution
(``groups = n_members``) and fully connected layers as one batched matrix product. The first
convolution sees the same input images for all members, so it is a single ordinary convolution
with ``n_members * c`` output channels. ``EnsembleDynamics.forward_loop`` runs the same
parameters member by member (for tests and the speed benchmark).

Policy (paper Fig. 3): conv layers on (o_t, o_{t-1}), flatten, concat a_{t-1}, fully connected
layers, ``action_scale * tanh`` output of the N modal commands.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["EnsembleDynamics", "Policy", "relative_loss", "relative_error", "conv_out_size"]


def conv_out_size(size: int, n_layers: int, patch: int = 3) -> list[int]:
    """Spatial sizes through the encoder: a ``patch`` x ``patch`` convolution of stride ``patch``
    (non-overlapping patches; 3 pixels = 1 lambda/D in ncpa_gym) and then 3x3, stride-2,
    padding-1 convolutions."""
    sizes = [size]
    for i in range(n_layers):
        sizes.append((sizes[-1] - patch) // patch + 1 if i == 0 else (sizes[-1] - 1) // 2 + 1)
    return sizes


def _conv_geometry(i: int, patch: int) -> tuple[int, int, int]:
    """(kernel, stride, padding) of encoder layer ``i``."""
    return (patch, patch, 0) if i == 0 else (3, 2, 1)


def _activation(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    table = {"elu": F.elu, "relu": F.relu, "silu": F.silu, "tanh": torch.tanh,
             "leaky_relu": F.leaky_relu}
    if name not in table:
        raise ValueError(f"unknown activation {name!r}; choose from {sorted(table)}")
    return table[name]


def patch_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, p: int) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, stride=p)`` for a p x p kernel, as one matrix product.

    Non-overlapping patches make im2col a reshape, and a GEMM is several times faster on a CPU than
    the convolution kernels for 2 input channels. x (B, C_in, S, S) with S divisible by p.
    """
    B, c_in, S, _ = x.shape
    n = S // p
    cols = x.reshape(B, c_in, n, p, n, p).permute(0, 2, 4, 1, 3, 5).reshape(B * n * n, c_in * p * p)
    out = torch.addmm(bias, cols, weight.reshape(weight.shape[0], -1).t())
    return out.reshape(B, n, n, -1).permute(0, 3, 1, 2)


def ensemble_patch_conv_transpose(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                                  n_members: int) -> torch.Tensor:
    """Grouped ``conv_transpose2d(stride=p)`` of a p x p kernel to K output channels per member.

    h (B, E*C, n, n), weight (E, C, K, p, p), bias (E, K) -> (B, E, K, n*p, n*p), as a batched
    GEMM.
    """
    B, _, n, _ = h.shape
    E, C, K, p, _ = weight.shape
    z = h.reshape(B, E, C, n * n).permute(1, 0, 3, 2).reshape(E, B * n * n, C)
    bias = bias.reshape(E, 1, K, 1).expand(E, 1, K, p * p).reshape(E, 1, K * p * p)
    out = torch.baddbmm(bias, z, weight.reshape(E, C, K * p * p))  # (E, B*n*n, K*p*p)
    out = out.reshape(E, B, n, n, K, p, p).permute(1, 0, 4, 2, 5, 3, 6)
    return out.reshape(B, E, K, n * p, n * p)


def frame_light(frame: torch.Tensor) -> torch.Tensor:
    """(B,) the light ``sum(o^3)`` of (B, H, W) observation frames ``o = cbrt(I - I_ideal)``:
    behind a coronagraph, proportional to the coronagraphic light."""
    return frame.pow(3).flatten(1).sum(-1)


# ---------------------------------------------------------------------------------------- losses
def relative_error(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Per-sample relative error ``||o - ô|| / sqrt(||o||^2 + eps)`` over the last two axes.

    ``pred`` and ``target`` broadcast against each other (e.g. (B, E, H, W) and (B, 1, H, W)).
    """
    num = torch.linalg.vector_norm(pred - target, dim=(-2, -1))
    den = torch.sqrt(target.pow(2).sum(dim=(-2, -1)) + eps)
    return num / den


def relative_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-7,
                  weights: torch.Tensor | None = None) -> torch.Tensor:
    """The relative dynamics loss of the paper (eq. 11): batch mean of :func:`relative_error`.

    With an ensemble, ``pred`` is (B, E, H, W), ``target`` (B, H, W) and the result is (E,), the
    loss of each member; ``weights`` (B, E) are the bootstrap multiplicities of the samples
    (a weighted mean per member). Without a member axis (pred (B, H, W)) the result is a scalar.
    """
    if pred.dim() == target.dim() + 1:
        target = target.unsqueeze(1)
    err = relative_error(pred, target, eps)
    if weights is None:
        return err.mean(dim=0)
    weights = weights.to(err.dtype)
    return (err * weights).sum(dim=0) / weights.sum(dim=0).clamp_min(1.0)


# ---------------------------------------------------------------------------------------- dynamics
class EnsembleDynamics(nn.Module):
    """Ensemble of ``n_members`` CNN dynamics models predicting o_{t+1} (see module docstring).

    ``forward(images, prev_action, action)`` with images (B, 2, H, W) = (o_t, o_{t-1}) and actions
    (B, N) returns the members' predictions (B, n_members, H, W).
    """

    def __init__(self, image_size: int, action_dim: int, n_members: int = 5,
                 channels: Sequence[int] = (8, 16), hidden: int = 128, activation: str = "silu",
                 patch: int = 3, joint_layers: int = 1, multiplicative: bool = False,
                 gate_channels: int = 0, gate_hidden: int = 16):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if joint_layers not in (1, 2):
            raise ValueError("joint_layers must be 1 or 2")
        self.joint_layers = int(joint_layers)
        if len(channels) < 1:
            raise ValueError("channels must not be empty")
        self.image_size = int(image_size)
        self.action_dim = int(action_dim)
        self.n_members = E = int(n_members)
        self.channels = channels
        self.hidden = int(hidden)
        self.activation = activation
        self.patch = int(patch)
        self._act = _activation(activation)
        self.sizes = conv_out_size(self.image_size, len(channels), self.patch)  # e.g. [33, 11, 6]
        s_last, c_last = self.sizes[-1], channels[-1]
        self.flat = c_last * s_last * s_last

        def stack(modules: list[nn.Module], name: str) -> nn.Parameter:
            return nn.Parameter(torch.stack([getattr(m, name).detach().clone() for m in modules]))

        # encoder: patch conv, then conv k3 s2 p1; channel list (2 -> c0 -> c1 ...)
        enc_w, enc_b = [], []
        c_in = 2
        for i, c in enumerate(channels):
            k, st, pd = _conv_geometry(i, self.patch)
            convs = [nn.Conv2d(c_in, c, k, stride=st, padding=pd) for _ in range(E)]
            enc_w.append(stack(convs, "weight"))  # (E, c, c_in, 3, 3)
            enc_b.append(stack(convs, "bias"))  # (E, c)
            c_in = c
        self.enc_w, self.enc_b = nn.ParameterList(enc_w), nn.ParameterList(enc_b)
        # bottleneck: FC(flat -> hidden), concat (a_{t-1}, a_t), FC(hidden + 2N -> flat)
        fc1 = [nn.Linear(self.flat, self.hidden) for _ in range(E)]
        joint_in = self.hidden + 2 * self.action_dim
        if self.joint_layers == 2:  # optional hidden layer after the commands join
            fcj = [nn.Linear(joint_in, self.hidden) for _ in range(E)]
            self.fcj_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fcj]))
            self.fcj_b = stack(fcj, "bias")
            joint_in = self.hidden
        # optional multiplicative join (Oh et al. 2015): fc(z) * fc(a) added to the joint layer's
        # pre-activation, so that a command's effect can scale with the state
        self.multiplicative = bool(multiplicative)
        if self.multiplicative:
            m_out = self.hidden if self.joint_layers == 2 else self.flat
            fm = [nn.Linear(self.hidden, self.hidden) for _ in range(E)]
            fa = [nn.Linear(2 * self.action_dim, self.hidden) for _ in range(E)]
            fo = [nn.Linear(self.hidden, m_out, bias=False) for _ in range(E)]
            self.fm_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fm]))
            self.fm_b = stack(fm, "bias")
            self.fa_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fa]))
            self.fa_b = stack(fa, "bias")
            self.fo_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fo]))
        fc2 = [nn.Linear(joint_in, self.flat) for _ in range(E)]
        self.fc1_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fc1]))  # (E, in, out)
        self.fc1_b = stack(fc1, "bias")
        self.fc2_w = nn.Parameter(torch.stack([m.weight.detach().t().clone() for m in fc2]))
        self.fc2_b = stack(fc2, "bias")
        # decoder: transposed convs back up the encoder's resolutions (c_last -> ... -> K or 1)
        dec_w, dec_b = [], []
        self.gate_channels = K = int(gate_channels)
        if K < 0:
            raise ValueError("gate_channels must be >= 0")
        outs = list(reversed(channels[:-1])) + [max(K, 1)]
        c_in = c_last
        for j, c in enumerate(outs):
            k, st, pd = _conv_geometry(len(channels) - 1 - j, self.patch)
            decs = [nn.ConvTranspose2d(c_in, c, k, stride=st, padding=pd) for _ in range(E)]
            dec_w.append(stack(decs, "weight"))  # (E, c_in, c, 3, 3)
            dec_b.append(stack(decs, "bias"))
            c_in = c
        self.dec_w, self.dec_b = nn.ParameterList(dec_w), nn.ParameterList(dec_b)
        # optional output gate: the decoder emits K maps, summed with per-pixel weights that a
        # 1x1-conv net computes from (o_t, o_{t-1}) (the observation is a pixel-wise non-linear
        # function of intensity). The net's hidden layer is shared by the members (per-member
        # ones cost 5x the memory traffic at full resolution); its output layer is per member.
        if K:
            self.gate_hidden = G = int(gate_hidden)
            self.g1 = nn.Conv2d(2, G, 1)
            self.g2_w = nn.Parameter(torch.zeros(E * K, G, 1, 1))  # gate starts closed: an
            self.g2_b = nn.Parameter(torch.zeros(E * K))  # untrained member predicts o_t
        # skip from the input level: per-pixel linear combination of (o_t, o_{t-1}); starts as o_t
        skip = torch.zeros(E, 2)
        skip[:, 0] = 1.0
        self.skip_w = nn.Parameter(skip)
        self.skip_b = nn.Parameter(torch.zeros(E))
        # the patch layers become plain matrix products when the image tiles exactly
        self._gemm_patch = self.image_size % self.patch == 0

    # ---------------------------------------------------------------- batched (grouped) forward
    def forward(self, images: torch.Tensor, prev_action: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        """Members' predictions (B, E, H, W).

        ``images`` (B, 2, H, W) and actions (B, N) are shared by all members; per-member inputs
        (images (B, E, 2, H, W), actions (B, E, N)) run member e on its own input (used by
        member-wise imagined roll-outs).
        """
        E, B = self.n_members, images.shape[0]
        act = self._act
        per_member = images.dim() == 5
        # encoder; the first layer sees the same input for every member -> one ordinary conv
        feats = []
        h = images
        for i, (w, b) in enumerate(zip(self.enc_w, self.enc_b)):
            w_in = w.reshape(-1, *w.shape[2:])  # (E*c, c_in, k, k)
            if i == 0 and per_member:
                h = self._first_layer_per_member(images, w, b)
            elif i == 0 and self._gemm_patch:
                h = act(patch_conv(h, w_in, b.reshape(-1), self.patch)).contiguous()
            else:
                _, st, pd = _conv_geometry(i, self.patch)
                h = act(F.conv2d(h, w_in, b.reshape(-1), stride=st, padding=pd,
                                 groups=1 if i == 0 else E))
            feats.append(h)  # (B, E*c, s, s)
        # bottleneck: per-member FC as batched matmul on (E, B, features)
        z = h.reshape(B, E, self.flat).transpose(0, 1)
        z = act(torch.baddbmm(self.fc1_b.unsqueeze(1), z, self.fc1_w))
        acts = torch.cat([prev_action, action], dim=-1)
        acts = acts.unsqueeze(0).expand(E, -1, -1) if acts.dim() == 2 else acts.transpose(0, 1)
        zc = torch.cat([z, acts], dim=-1)
        fcj = (self.fcj_b, self.fcj_w) if self.joint_layers == 2 else (self.fc2_b, self.fc2_w)
        h = torch.baddbmm(fcj[0].unsqueeze(1), zc, fcj[1])
        if self.multiplicative:
            h = h + self._product(z, acts)
        if self.joint_layers == 2:
            h = torch.baddbmm(self.fc2_b.unsqueeze(1), act(h), self.fc2_w)
        z = h  # (E, B, flat)
        c_last, s_last = self.channels[-1], self.sizes[-1]
        h = z.transpose(0, 1).reshape(B, E * c_last, s_last, s_last)
        # decoder with additive skips from the encoder
        n_dec = len(self.dec_w)
        for j, (w, b) in enumerate(zip(self.dec_w, self.dec_b)):
            h = act(h + feats[-1 - j])
            if j == n_dec - 1 and self._gemm_patch:
                h = ensemble_patch_conv_transpose(h, w, b, E)  # (B, E, K, H, W)
                break
            k, st, pd = _conv_geometry(n_dec - 1 - j, self.patch)
            out_pad = self.sizes[-2 - j] - ((h.shape[-1] - 1) * st - 2 * pd + k)
            w_in = w.reshape(-1, *w.shape[2:])  # (E*c_in, c_out, k, k)
            h = F.conv_transpose2d(h, w_in, b.reshape(-1), stride=st, padding=pd,
                                   output_padding=out_pad, groups=E)
        h = h.reshape(B, E, -1, *h.shape[-2:])  # (B, E, K, H, W)
        # skip from the input level: per-member linear combination of o_t and o_{t-1}
        x = images if per_member else images[:, None]  # (B, E or 1, 2, H, W)
        skip = (x[:, :, 0] * self.skip_w[:, 0, None, None]
                + x[:, :, 1] * self.skip_w[:, 1, None, None]
                + self.skip_b[:, None, None])
        if self.gate_channels:
            return (h * self._gate(x)).sum(dim=2) + skip
        return h[:, :, 0] + skip  # (B, E, H, W)

    def _product(self, z: torch.Tensor, acts: torch.Tensor) -> torch.Tensor:
        """Multiplicative join (E, B, out) of image features z (E, B, hidden) and commands."""
        zm = torch.baddbmm(self.fm_b.unsqueeze(1), z, self.fm_w)
        am = torch.baddbmm(self.fa_b.unsqueeze(1), acts, self.fa_w)
        return torch.bmm(zm * am, self.fo_w)

    def _gate(self, x: torch.Tensor) -> torch.Tensor:
        """Per-pixel gate weights (B, E, K, H, W) from x (B, E or 1, 2, H, W)."""
        B, Ex, _, H, W = x.shape
        g = self._act(self.g1(x.reshape(B * Ex, 2, H, W))).reshape(B, Ex * self.gate_hidden, H, W)
        w2 = self.g2_w
        if Ex == 1:  # shared input: every member's output layer reads the same hidden maps
            g = F.conv2d(g, w2, self.g2_b)
        else:
            g = F.conv2d(g, w2, self.g2_b, groups=Ex)
        return g.reshape(B, self.n_members, -1, H, W)

    def _first_layer_per_member(self, images: torch.Tensor, w: torch.Tensor,
                                b: torch.Tensor) -> torch.Tensor:
        """First encoder layer on per-member inputs (B, E, 2, S, S) -> (B, E*c, n, n)."""
        E, B, S = self.n_members, images.shape[0], images.shape[-1]
        c = w.shape[1]
        if self._gemm_patch:
            p, n = self.patch, S // self.patch
            cols = images.reshape(B, E, 2, n, p, n, p).permute(1, 0, 3, 5, 2, 4, 6)
            cols = cols.reshape(E, B * n * n, 2 * p * p)
            out = torch.baddbmm(b.unsqueeze(1), cols, w.reshape(E, c, -1).transpose(1, 2))
            out = out.reshape(E, B, n, n, c).permute(1, 0, 4, 2, 3).reshape(B, E * c, n, n)
            return self._act(out)
        _, st, pd = _conv_geometry(0, self.patch)
        return self._act(F.conv2d(images.reshape(B, E * 2, S, S), w.reshape(-1, *w.shape[2:]),
                                  b.reshape(-1), stride=st, padding=pd, groups=E))

    # ---------------------------------------------------------------- reference: member by member
    def forward_member(self, e: int, images: torch.Tensor, prev_action: torch.Tensor,
                       action: torch.Tensor) -> torch.Tensor:
        """Prediction of member ``e`` alone, (B, H, W); same maths as :meth:`forward`."""
        act = self._act
        feats = []
        h = images
        for i, (w, b) in enumerate(zip(self.enc_w, self.enc_b)):
            _, st, pd = _conv_geometry(i, self.patch)
            h = act(F.conv2d(h, w[e], b[e], stride=st, padding=pd))
            feats.append(h)
        z = act(h.flatten(1) @ self.fc1_w[e] + self.fc1_b[e])
        acts = torch.cat([prev_action, action], dim=-1)
        zc = torch.cat([z, acts], dim=-1)
        h = zc @ self.fcj_w[e] + self.fcj_b[e] if self.joint_layers == 2 else \
            zc @ self.fc2_w[e] + self.fc2_b[e]
        if self.multiplicative:
            h = h + ((z @ self.fm_w[e] + self.fm_b[e]) * (acts @ self.fa_w[e] + self.fa_b[e])) \
                @ self.fo_w[e]
        z = act(h) @ self.fc2_w[e] + self.fc2_b[e] if self.joint_layers == 2 else h
        h = z.reshape(images.shape[0], self.channels[-1], self.sizes[-1], self.sizes[-1])
        for j, (w, b) in enumerate(zip(self.dec_w, self.dec_b)):
            h = act(h + feats[-1 - j])
            k, st, pd = _conv_geometry(len(self.dec_w) - 1 - j, self.patch)
            out_pad = self.sizes[-2 - j] - ((h.shape[-1] - 1) * st - 2 * pd + k)
            h = F.conv_transpose2d(h, w[e], b[e], stride=st, padding=pd, output_padding=out_pad)
        skip = (images * self.skip_w[e].view(1, 2, 1, 1)).sum(1) + self.skip_b[e]
        if self.gate_channels:
            K = self.gate_channels
            g = F.conv2d(act(self.g1(images)), self.g2_w[e * K:(e + 1) * K],
                         self.g2_b[e * K:(e + 1) * K])
            return (h * g).sum(1) + skip
        return h[:, 0] + skip

    def forward_loop(self, images: torch.Tensor, prev_action: torch.Tensor,
                     action: torch.Tensor) -> torch.Tensor:
        """The ensemble as a Python loop over members (B, E, H, W); for tests and benchmarks."""
        return torch.stack([self.forward_member(e, images, prev_action, action)
                            for e in range(self.n_members)], dim=1)

    def extra_repr(self) -> str:
        return (f"members={self.n_members}, image={self.image_size}, actions={self.action_dim}, "
                f"channels={self.channels}, hidden={self.hidden}, sizes={self.sizes}, "
                f"patch={self.patch}, joint_layers={self.joint_layers}, "
                f"multiplicative={self.multiplicative}, gate_channels={self.gate_channels}")


# ---------------------------------------------------------------------------------------- policy
class Policy(nn.Module):
    """Deterministic CNN policy pi(s_t) -> a_t in [-action_scale, action_scale]^N."""

    def __init__(self, image_size: int, action_dim: int, channels: Sequence[int] = (8, 16),
                 hidden: Sequence[int] = (256,), activation: str = "silu",
                 action_scale: float = 1.0, patch: int = 3, intensity_head: bool = False,
                 twin_odd: bool = False, demodulated_head: bool = False):
        super().__init__()
        self.twin_odd = bool(twin_odd)
        self.image_size, self.action_dim = int(image_size), int(action_dim)
        self.action_scale = float(action_scale)
        self._act = _activation(activation)
        convs, c_in = [], 2
        for i, c in enumerate(channels):
            k, st, pd = _conv_geometry(i, int(patch))
            convs.append(nn.Conv2d(c_in, int(c), k, stride=st, padding=pd))
            c_in = int(c)
        self.convs = nn.ModuleList(convs)
        self.patch = int(patch)
        self._gemm_patch = self.image_size % self.patch == 0
        s = conv_out_size(self.image_size, len(convs), int(patch))[-1]
        fcs, d_in = [], c_in * s * s + self.action_dim  # a_{t-1} joins at the first FC layer
        for h in hidden:
            fcs.append(nn.Linear(d_in, int(h)))
            d_in = int(h)
        self.fcs = nn.ModuleList(fcs)
        self.out = nn.Linear(d_in, self.action_dim)
        # start close to the zero command (open loop), so that early policies do no harm
        with torch.no_grad():
            self.out.weight.mul_(0.01)
            self.out.bias.zero_()
        # beyond the paper (PO4NCPAConfig.policy_intensity_head): a linear map of the frames'
        # intensities and a_{t-1}, added to the command, zero at the start
        self.intensity = None
        if intensity_head:
            self.intensity = nn.Linear(2 * self.image_size ** 2 + self.action_dim, self.action_dim)
            nn.init.zeros_(self.intensity.weight)
            nn.init.zeros_(self.intensity.bias)
        # beyond the paper (PO4NCPAConfig.policy_demodulated_head): a linear map of the
        # probe-demodulated frame difference, zero at the start
        self.demodulated = None
        if demodulated_head:
            self.demodulated = nn.Linear(self.image_size ** 2, self.action_dim)
            nn.init.zeros_(self.demodulated.weight)
            nn.init.zeros_(self.demodulated.bias)
        # beyond the paper, zero (the paper's policy) unless set: a known probe command added to
        # the network's, its sign alternating with the previous command's (see ``forward``)
        self.register_buffer("probe", torch.zeros(self.action_dim))
        # beyond the paper, one (the paper's policy) unless set (ImitationConfig.loop_gain): the
        # loop gain g of an integrator on the network's command, the residual it estimates
        self.register_buffer("gain", torch.ones(()))
        # beyond the paper, zero (a constant probe) unless set (ImitationConfig.probe_scaling):
        # the frame light sum(o_t^3) at and above which the probe is whole; below it the probe
        # is scaled by sqrt(light / probe_light), the probe's light following the frame's
        self.register_buffer("probe_light", torch.zeros(()))

    def forward(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The command: the network's times the loop gain (one unless set), plus ``+probe`` if
        the previous command's projection on the probe is <= 0 and ``-probe`` if it is > 0. The
        probe's sign thus alternates from frame to frame (from ``+probe`` at a flat start), a
        known diversity between consecutive frames (pair-wise probing), computed from the
        observation alone."""
        action = self.executed(images, prev_action)
        if self.probe.any():
            action = action + self.probe_term(images, prev_action)
        return action

    def executed(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The network's command times the loop gain (exact where the gain is one, the paper's):
        what the DM executes, before the probe."""
        return self.gain * self.command(images, prev_action)

    def probe_term(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """(B, N) the probe this frame adds: ``-probe`` after a previous command with a positive
        projection on it, ``+probe`` otherwise; with ``probe_light`` set, times
        ``min(1, sqrt(L / probe_light))``, ``L = sum(o_t^3)`` the newest frame's light (behind a
        coronagraph, proportional to the coronagraphic light)."""
        flip = (prev_action * self.probe).sum(-1, keepdim=True) > 0
        scaled = self.probe * self.probe_scale(images[:, 0])
        return torch.where(flip, -scaled, scaled)

    def probe_scale(self, frame: torch.Tensor) -> torch.Tensor:
        """(B, 1) the probe's light scale after this (B, H, W) frame: one for a constant probe."""
        if not self.probe_light > 0:
            return torch.ones(frame.shape[0], 1, dtype=frame.dtype, device=frame.device)
        light = frame_light(frame).unsqueeze(-1).clamp_min(0.0)
        return (light / self.probe_light).sqrt().clamp(max=1.0)

    def demodulated_difference(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """(B, H*W) ``s (o_t^3 - o_{t-1}^3) / k``: ``s`` the sign of the last probe in
        ``a_{t-1}`` (0 without a probe), ``k`` its light scale (from ``o_{t-1}``, the frame it
        was set after)."""
        sign = torch.sign((prev_action * self.probe).sum(-1, keepdim=True))
        scale = self.probe_scale(images[:, 1]).clamp_min(1e-3)
        difference = (images[:, 0].pow(3) - images[:, 1].pow(3)).flatten(1)
        return sign * difference / scale

    def command(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The network's command, without the probe. With ``twin_odd`` (beyond the paper,
        ``PO4NCPAConfig.policy_twin_odd``) it is made odd under the optics' sign twin:
        ``(f(o, o', a) - f(rot o, rot o', -a)) / 2``, ``rot`` the 180-degree rotation of the
        frames (one pass over both halves of the batch)."""
        if not self.twin_odd:
            return self._network(images, prev_action)
        both = self._network(torch.cat([images, images.flip(-2, -1)]),
                             torch.cat([prev_action, -prev_action]))
        own, twin = both.chunk(2)
        return 0.5 * (own - twin)

    def _network(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        action = self.cnn(images, prev_action)
        if self.heads():
            action = action + self.linear_heads(images, prev_action)
        return action

    def cnn(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The paper's network: the convolutions, then the FC layers with ``a_{t-1}``."""
        h = images
        for i, conv in enumerate(self.convs):
            if i == 0 and self._gemm_patch:
                h = self._act(patch_conv(h, conv.weight, conv.bias, self.patch)).contiguous()
            else:
                h = self._act(conv(h))
        h = torch.cat([h.flatten(1), prev_action], dim=-1)
        for fc in self.fcs:
            h = self._act(fc(h))
        return self.action_scale * torch.tanh(self.out(h))

    def heads(self) -> list[nn.Linear]:
        """The linear heads beyond the paper that this policy has (intensity, demodulated)."""
        return [h for h in (self.intensity, self.demodulated) if h is not None]

    def head_inputs(self, images: torch.Tensor, prev_action: torch.Tensor) -> list[torch.Tensor]:
        """The inputs of :meth:`heads`, in their order."""
        inputs = []
        if self.intensity is not None:
            inputs.append(torch.cat([images.pow(3).flatten(1), prev_action], -1))
        if self.demodulated is not None:
            inputs.append(self.demodulated_difference(images, prev_action))
        return inputs

    def linear_heads(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The sum of the linear heads' commands."""
        return sum(h(x) for h, x in zip(self.heads(), self.head_inputs(images, prev_action)))


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """Disable parameter gradients of ``module`` (inputs still get theirs)."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(module.parameters(), flags):
            p.requires_grad_(f)
