"""VGF-Net (Visual-Geometric Fusion Network) in torch, with the paper's ablations as config switches.

One forward pass is one moment ``t`` (paper Sec. "Method"):

* ``V = F^v(I)``: image encoder (ResNet-18 for ``paper``, a small CNN for ``lite``) followed by a
  learned *view transform* from the perspective feature map to the ``W x W`` top-down window
  (a fully connected layer per image column over (channels x rows) -> (channels x window rows),
  shared by all columns, then a learned linear map from image columns to window columns).
* ``G = F^g(M, known)``; ``R^c = F^c(V, G)``; ``M^c = M + R^c``; ``G^c = F^{gc}(M^c, known)``.
* VG representation: the ``N`` keypoints (``p + offset_in / 2``) get soft directional distances
  ``d_{i,k}`` in ``M^c`` (:func:`services.mapper.vg.ray_distances`), weights ``W_{i,k}``, and per
  direction vectors ``U_{i,k} = relu(F^v_k(W V_i) + F^g_k(W G^c_i, geo_{i,k}))`` (per-direction fully
  connected layers), then a shared linear layer. ``geo`` holds ``d_{i,k}``, the keypoint height, its
  difference to ``M^c`` at the keypoint, ``known`` there and an in-window flag. Each ``U_{i,k}`` is
  spread over the window by a cone along direction ``k`` reaching the hit distance
  (:func:`services.mapper.vg.propagation_maps`), giving per-direction maps ``S_k``.
* DAM: ``Q_{j,k} = G^c_j S_k(j)^T`` (outer product of channels), max over the ``K`` directions,
  ``R^r = F^r(V, Q')``, ``M^r_{t+1} = M^c + R^r``.
* Offsets: ``Delta p = max_k sum_i alpha_{i,k} (p_i - mean p)``, ``alpha`` a softmax over keypoints
  of a channel of ``U_{i,k}``; fed back as ``offset_in`` at the next moment.

Inputs and outputs follow docs/CONTRACTS.md ("VGF-Net model inputs and outputs").
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from services.mapper import vg
from services.mapper.backends import OUTPUT_NAMES as OUTPUT_NAMES  # the contract's (re-exported)
from services.mapper.model_config import ModelConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def input_names(cfg: ModelConfig) -> list[str]:
    """ONNX / contract input names in positional order."""
    names = ["image"]
    if cfg.depth:
        names.append("depth")
    return names + ["height_map", "known", "keypoints", "kp_valid", "offset_in"]


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """ResNet basic block (He et al. 2016)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)), inplace=True)


def res_stage(cin: int, cout: int, stride: int, blocks: int = 2) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride), *[BasicBlock(cout, cout) for _ in range(blocks - 1)])


class ResNet18Features(nn.Module):
    """ResNet-18 (conv1 .. layer4); returns layer3 (stride 16) fused with upsampled layer4."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        self.layer1 = res_stage(64, 64, 1)
        self.layer2 = res_stage(64, 128, 2)
        self.layer3 = res_stage(128, 256, 2)
        self.layer4 = res_stage(256, 512, 2)
        self.lat3 = nn.Conv2d(256, out_ch, 1)
        self.lat4 = nn.Conv2d(512, out_ch, 1)
        self.stride = 16

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layer2(self.layer1(self.stem(x)))
        c3 = self.layer3(x)
        c4 = self.layer4(c3)
        up = F.interpolate(self.lat4(c4), scale_factor=2.0, mode="nearest")
        return F.relu(self.lat3(c3) + up)


class SmallCNN(nn.Module):
    """The ``lite`` image backbone: four 3x3 convolutions, stride 8."""

    def __init__(self, in_ch: int, width: int, out_ch: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            conv_bn(in_ch, width, 3, 2),
            conv_bn(width, 2 * width, 3, 2),
            conv_bn(2 * width, out_ch, 3, 2),
            conv_bn(out_ch, out_ch, 3, 1),
        )
        self.stride = 8

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _interp_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """Linear interpolation matrix ``(n_in, n_out)`` (align_corners=False) used to initialise a resampler."""
    m = torch.zeros(n_in, n_out)
    for o in range(n_out):
        x = (o + 0.5) * n_in / n_out - 0.5
        x = min(max(x, 0.0), n_in - 1.0)
        i0 = int(x)
        i1 = min(i0 + 1, n_in - 1)
        f = x - i0
        m[i0, o] += 1.0 - f
        m[i1, o] += f
    return m


class ViewTransform(nn.Module):
    """Perspective image features ``(B, Cf, Hf, Wf)`` to a top-down window ``(B, C, W, W)``.

    Each image column is mapped to the window's rows by one fully connected layer over (channels x
    image rows), shared across columns; image columns are then resampled to window columns by a
    learned ``Wf x W`` matrix (initialised to linear interpolation). Window columns grow to the drone's
    right like image columns, and the network learns which image row sees which distance.
    """

    def __init__(self, cin: int, hf: int, wf: int, reduce: int, cout: int, window: int) -> None:
        super().__init__()
        self.reduce = nn.Sequential(
            nn.Conv2d(cin, reduce, 1, bias=False), nn.BatchNorm2d(reduce), nn.ReLU(inplace=True)
        )
        self.fc = nn.Linear(reduce * hf, cout * window)
        self.cols = nn.Parameter(_interp_matrix(wf, window))
        self.post = nn.Sequential(nn.BatchNorm2d(cout), nn.ReLU(inplace=True), conv_bn(cout, cout))
        self.cout, self.window = cout, window

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.reduce(x)
        B, C, Hf, Wf = x.shape
        cols = x.permute(0, 3, 1, 2).reshape(B, Wf, C * Hf)
        y = self.fc(cols).reshape(B, Wf, self.cout, self.window).permute(0, 2, 3, 1)  # (B, C, rows, Wf)
        y = torch.matmul(y, self.cols)  # (B, C, rows, W)
        return self.post(y)


class ImageEncoder(nn.Module):
    """``F^v``: image (and optional depth) to the visual representation ``V`` ``(B, C, W, W)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        in_ch = 4 if cfg.depth else 3
        side = cfg.image_size // cfg.image_pool
        if cfg.size == "paper":
            feat_ch, reduce = 128, cfg.channels
            self.backbone: nn.Module = ResNet18Features(in_ch, feat_ch)
        else:
            feat_ch, reduce = 2 * cfg.enc_width + 16, 16
            self.backbone = SmallCNN(in_ch, cfg.enc_width, feat_ch)
        hf = side // self.backbone.stride
        self.view = ViewTransform(feat_ch, hf, hf, reduce, cfg.channels, cfg.window)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        x = (image - self.mean) / self.std
        if self.cfg.depth:
            if depth is None:
                raise ValueError("this RGB-D model needs the depth input")
            d = torch.clamp(depth, 0.0, self.cfg.depth_max) * (2.0 / self.cfg.depth_max) - 1.0
            x = torch.cat([x, d], dim=1)
        if self.cfg.image_pool > 1:
            x = F.avg_pool2d(x, self.cfg.image_pool)
        return self.view(self.backbone(x))


class MapEncoder(nn.Module):
    """``F^g`` / ``F^{gc}``: ``(M / scale, known)`` to ``(B, C, W, W)`` at full window resolution."""

    def __init__(self, cfg: ModelConfig, deep: bool) -> None:
        super().__init__()
        w, c = cfg.enc_width, cfg.channels
        if cfg.size == "paper" and deep:
            # ResNet-18 layout (4 stages x 2 basic blocks) without striding: the window is only 20x20.
            self.net: nn.Module = nn.Sequential(
                conv_bn(2, w),
                res_stage(w, w, 1),
                res_stage(w, w, 1),
                res_stage(w, 2 * w, 1),
                res_stage(2 * w, 2 * w, 1),
                nn.Conv2d(2 * w, c, 1),
            )
        elif cfg.size == "paper":
            self.net = nn.Sequential(conv_bn(2, w), res_stage(w, w, 1), nn.Conv2d(w, c, 1))
        elif deep:
            self.net = nn.Sequential(
                conv_bn(2, w),
                conv_bn(w, w),
                conv_bn(w, w, dilation=2),
                conv_bn(w, w, dilation=4),
                conv_bn(w, c),
            )
        else:
            self.net = nn.Sequential(conv_bn(2, w), conv_bn(w, w, dilation=2), conv_bn(w, c))

    def forward(self, m: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([m, known], dim=1))


class ResidualHead(nn.Module):
    """``F^c`` / ``F^r``: two stacked 3x3 conv + BN with a (stride 1) max-pool, then a 1x1 to one map.

    With ``zero_init`` the last layer starts at zero, so a residual head starts as the identity update.
    """

    def __init__(self, cin: int, width: int, zero_init: bool = True) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn(cin, width), nn.MaxPool2d(3, 1, 1), conv_bn(width, width))
        self.out = nn.Conv2d(width, 1, 1)
        if zero_init:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(x))


class PerDirectionLinear(nn.Module):
    """``K`` independent fully connected layers applied to ``(B, N, K, Cin)`` -> ``(B, N, K, Cout)``."""

    def __init__(self, k: int, cin: int, cout: int, bias: bool = True) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(k, cin, cout) * (1.0 / cin) ** 0.5)
        self.bias = nn.Parameter(torch.zeros(k, cout)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, K, C = x.shape
        y = torch.matmul(x.permute(2, 0, 1, 3).reshape(K, B * N, C), self.weight)  # (K, B*N, D)
        y = y.reshape(K, B, N, -1).permute(1, 2, 0, 3)
        return y if self.bias is None else y + self.bias


class VGFNet(nn.Module):
    """VGF-Net; ``forward`` is one moment. See the module docstring and ``models/MODEL_CARD.md``."""

    N_GEO = 5  # d_{i,k}, h_i, h_i - M^c(p_i), known(p_i), in-window

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.channels
        self.fv = ImageEncoder(cfg)
        if not cfg.uses_map:
            self.head = ResidualHead(C, C, zero_init=False)
            return
        self.fg = MapEncoder(cfg, deep=True)
        self.fc = ResidualHead(2 * C, C, zero_init=cfg.residual)
        if not cfg.uses_vg:
            return
        self.fgc = MapEncoder(cfg, deep=False)
        D = cfg.vg_dim
        self.fv_k = PerDirectionLinear(cfg.n_directions, C, D)
        self.fg_k = PerDirectionLinear(cfg.n_directions, C + self.N_GEO, D, bias=False)
        self.u_out = nn.Linear(D, D + 1)  # D feature channels + 1 offset-attention logit
        self.gq = nn.Conv2d(C, cfg.dam_channels, 1)
        if cfg.uses_dam:
            q_ch = cfg.dam_channels * (D + 2)
        else:
            q_ch = cfg.dam_channels + D + 1
        self.fr = ResidualHead(C + q_ch, C)
        self.offset_gain = nn.Parameter(torch.full((3,), 0.1))

    # ------------------------------------------------------------------------------------------
    def forward(
        self,
        image: torch.Tensor,
        height_map: torch.Tensor,
        known: torch.Tensor,
        keypoints: torch.Tensor,
        kp_valid: torch.Tensor,
        offset_in: torch.Tensor,
        depth: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One moment.

        Args (docs/CONTRACTS.md): image ``(B, 3, 224, 224)`` RGB in [0, 1]; height_map ``(B, 1, W, W)``
        metres (unknown = 0); known ``(B, 1, W, W)``; keypoints ``(B, N, 3)`` window (u, v, h);
        kp_valid ``(B, N)``; offset_in ``(B, 3)``; depth ``(B, 1, 224, 224)`` metres (RGB-D only).

        Returns ``(height_out, height_coarse, offset_out)``: ``M^r_{t+1}`` ``(B, 1, W, W)``,
        ``M^c_t`` ``(B, 1, W, W)`` (metres) and the keypoint offset ``(B, 3)`` for the next moment.
        """
        cfg = self.cfg
        s = cfg.height_scale
        V = self.fv(image, depth)
        # Keeps every contract input in the graph (and the ONNX signature) whatever the variant.
        keep = 0.0 * (
            height_map.mean() + known.mean() + keypoints.mean() + kp_valid.mean() + offset_in.mean()
        )
        if not cfg.uses_map:
            out = self.head(V) * s
            return out, out, torch.zeros_like(offset_in) + keep
        m = height_map / s
        G = self.fg(m, known)
        rc = self.fc(torch.cat([V, G], dim=1))
        coarse = (m + rc) if cfg.residual else rc  # in units of s
        if not cfg.uses_vg:
            return coarse * s, coarse * s, torch.zeros_like(offset_in) + keep
        Gc = self.fgc(coarse, known)
        q, offset = self.vg_dam(V, Gc, coarse * s, known, keypoints, kp_valid, offset_in)
        refined = coarse + self.fr(torch.cat([V, q], dim=1))
        return refined * s, coarse * s, offset + keep

    # ------------------------------------------------------------------------------------------
    def vg_dam(
        self,
        V: torch.Tensor,
        Gc: torch.Tensor,
        mc: torch.Tensor,
        known: torch.Tensor,
        keypoints: torch.Tensor,
        kp_valid: torch.Tensor,
        offset_in: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """VG representation + DAM (or its no-DAM ablation): ``(Q' (B, Cq, W, W), offset (B, 3))``."""
        cfg = self.cfg
        s = cfg.height_scale
        W = cfg.window
        K = cfg.n_directions
        dmax = cfg.ray_length
        p = keypoints + 0.5 * offset_in[:, None, :]  # average of p + offset and p
        uv = p[..., :2]
        h = p[..., 2:3] / s
        inside = ((uv >= 0.0) & (uv <= float(W))).all(-1).to(p.dtype)  # (B, N)
        valid = kp_valid * inside
        dist = vg.ray_distances(mc, uv, K, cfg.tau, cfg.temp, cfg.ray_step, dmax)  # (B, N, K) cells
        wk = vg.direction_weights(dist, cfg.weight_scale)  # (B, N, K)
        v_i = vg.sample_map(V, uv)  # (B, N, C)
        g_i = vg.sample_map(Gc, uv)
        m_i = vg.sample_map(mc / s, uv)  # (B, N, 1)
        k_i = vg.sample_map(known, uv)
        geo = torch.cat([h, h - m_i, k_i, inside[..., None]], dim=-1)  # (B, N, 4)
        B, N, _ = p.shape
        w4 = wk[..., None]
        xv = w4 * v_i[:, :, None, :]
        xg = torch.cat(
            [
                w4 * g_i[:, :, None, :],
                (dist / dmax)[..., None],
                geo[:, :, None, :].expand(B, N, K, geo.shape[-1]),
            ],
            dim=-1,
        )
        u = self.u_out(F.relu(self.fv_k(xv) + self.fg_k(xg)))  # (B, N, K, D + 1)
        u = u * valid[:, :, None, None]
        D = cfg.vg_dim
        u_feat, logit = u[..., :D], u[..., D]
        # Spread each U_{i,k} over the window along direction k, up to the hit distance.
        a = vg.propagation_maps_knp(
            uv, dist, W, W, cfg.cone_kappa, cfg.cone_margin, cfg.cone_sharpness, cfg.cone_core
        )  # (B, K, N, P)
        a = a * (wk * valid[..., None]).transpose(1, 2)[..., None]
        num = torch.matmul(u_feat.permute(0, 2, 3, 1), a)  # (B, K, D, P)
        den = a.sum(2)  # (B, K, P)
        S = torch.cat([num / (1.0 + den)[:, :, None], torch.log1p(den)[:, :, None]], dim=2)  # (B, K, D+1, P)
        gq = self.gq(Gc).reshape(B, cfg.dam_channels, 1, W * W)  # (B, Cq, 1, P)
        if cfg.uses_dam:
            # Q_{j,c,h,k} = G^c_{j,c} S_{k,h}(j), max over k. A product with a fixed G^c_{j,c} is largest
            # at the largest or the smallest S over k, so max_k Q = max(G^c max_k S, G^c min_k S):
            # exactly the paper's max over directions, without building the K-fold tensor.
            ones = torch.ones_like(S[:, 0, :1])  # (B, 1, P): passes G^c itself through
            smax = torch.cat([torch.amax(S, dim=1), ones], dim=1)[:, None]  # (B, 1, D+2, P)
            smin = torch.cat([torch.amin(S, dim=1), ones], dim=1)[:, None]
            q = torch.maximum(gq * smax, gq * smin).reshape(B, -1, W, W)  # (B, Cq*(D+2), W, W)
        else:
            q = torch.cat([gq.reshape(B, -1, W, W), S.mean(1).reshape(B, -1, W, W)], dim=1)
        # Keypoint offsets: DAM over the keypoints' (centred) positions.
        vsum = valid.sum(1, keepdim=True).clamp(min=1.0)
        pbar = (p * valid[..., None]).sum(1, keepdim=True) / vsum[..., None]
        pc = (p - pbar) * valid[..., None]  # (B, N, 3)
        alpha = torch.softmax(logit + (valid[..., None] - 1.0) * 1e4, dim=1)  # (B, N, K)
        disp = torch.einsum("bnk,bnc->bkc", alpha, pc)  # (B, K, 3)
        raw = torch.amax(disp, dim=1) if cfg.uses_dam else disp.mean(1)
        om = cfg.offset_max
        offset = om * torch.tanh(self.offset_gain * raw / om)
        return q, offset


def build_model(cfg: ModelConfig) -> VGFNet:
    return VGFNet(cfg)


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[dict, ModelConfig]:
    """The weights (``state_dict``) and the model config of a checkpoint written by ``vgf-train``
    (``final.pt`` / ``last.pt``: the config travels with the weights under ``"config"``); builds no model.

    Raises:
        FileNotFoundError: there is no file at ``path``.
        ValueError: the file holds no ``"model"`` / ``"config"`` (not a ``vgf-train`` checkpoint).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    ck = torch.load(p, map_location=map_location, weights_only=False)
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"{p} is not a vgf-train checkpoint (needs 'model' and 'config')")
    return ck["model"], ModelConfig.from_dict(ck["config"])


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[VGFNet, ModelConfig]:
    """A trained model (eval mode) and its config from a checkpoint written by ``vgf-train``."""
    state, cfg = read_checkpoint(path, map_location)
    model = build_model(cfg)
    model.load_state_dict(state)
    return model.eval(), cfg


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def dummy_inputs(cfg: ModelConfig, batch: int = 1, generator: torch.Generator | None = None) -> dict:
    """Random inputs of the contract shapes (for tests, export and timing)."""
    g = generator
    W, N = cfg.window, cfg.n_keypoints
    hm = torch.rand(batch, 1, W, W, generator=g) * 30.0 * (torch.rand(batch, 1, W, W, generator=g) > 0.6)
    kp = torch.cat(
        [torch.rand(batch, N, 2, generator=g) * W, torch.rand(batch, N, 1, generator=g) * 30.0], -1
    )
    d = {
        "image": torch.rand(batch, 3, cfg.image_size, cfg.image_size, generator=g),
        "height_map": hm,
        "known": (torch.rand(batch, 1, W, W, generator=g) > 0.1).float(),
        "keypoints": kp,
        "kp_valid": (torch.rand(batch, N, generator=g) > 0.2).float(),
        "offset_in": torch.randn(batch, 3, generator=g) * 0.3,
    }
    if cfg.depth:
        d["depth"] = torch.rand(batch, 1, cfg.image_size, cfg.image_size, generator=g) * 100.0
    return d
