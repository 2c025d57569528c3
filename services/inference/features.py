"""Dense per-pixel image features at the prediction resolution (Sec. III-B), behind one interface.

Preprocessing is the paper's, at other sizes: resize (short side to ``resize`` pixels), centre
crop to ``crop`` x ``crop``; features are then produced at ``out`` x ``out``. The paper scales to
a height of 1078 and crops 910 x 910 on its GPU; inference's defaults, 224 / 224 / 56, are what two
CPU cores run at the camera's rate (DINOv2 on a 910 crop would be 4,225 tokens, not 256). The
supervision masks are at the ``out`` grid, not the camera's, for the same reason. The camera
model is carried through the same resize, crop and downscale so features and intrinsics agree.

Two backends:
- ``FilterBankExtractor``: weight-free multi-scale colour (CIE Lab) and texture (oriented
  gradient and band-pass energies) statistics; fast on CPU.
- ``Dinov2Extractor``: DINOv2 ViT-S/14 patch features (384-d), the paper's backbone, loaded only
  from a local checkpoint in the facebookresearch layout (see ``dinov2_backbone``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from proto.messages import CameraModel


@dataclass(frozen=True)
class Geometry:
    """Where the output pixels of one input size come from: resize, centre crop, downscale.

    Pixel (row i, column j) has its centre at u = j, v = i, so a scale s maps u to
    (u + 0.5) * s - 0.5 and a crop at (x0, y0) maps u to u - x0.
    """

    in_h: int
    in_w: int
    resized_h: int
    resized_w: int
    x0: int
    y0: int
    crop: int
    out: int

    @classmethod
    def of(cls, in_h: int, in_w: int, resize: int, crop: int, out: int) -> Geometry:
        s = resize / min(in_h, in_w)
        rh, rw = max(crop, round(in_h * s)), max(crop, round(in_w * s))
        return cls(in_h, in_w, rh, rw, (rw - crop) // 2, (rh - crop) // 2, crop, out)

    def camera(self, cam: CameraModel) -> CameraModel:
        """The camera model of the output grid: intrinsics scaled and shifted, same extrinsics."""
        sx, sy = self.resized_w / self.in_w, self.resized_h / self.in_h
        f = self.out / self.crop
        cx = ((cam.cx + 0.5) * sx - 0.5 - self.x0 + 0.5) * f - 0.5
        cy = ((cam.cy + 0.5) * sy - 0.5 - self.y0 + 0.5) * f - 0.5
        return CameraModel(
            width=self.out,
            height=self.out,
            fx=cam.fx * sx * f,
            fy=cam.fy * sy * f,
            cx=cx,
            cy=cy,
            T_world_camera=list(cam.T_world_camera),
        )

    def crop_image(self, image: np.ndarray) -> torch.Tensor:
        """uint8 (H, W, 3) -> float32 (1, 3, crop, crop) in [0, 1]."""
        x = torch.from_numpy(image.copy()).permute(2, 0, 1)[None].float() / 255.0
        if (self.resized_h, self.resized_w) != (self.in_h, self.in_w):
            x = F.interpolate(x, size=(self.resized_h, self.resized_w), mode="bilinear", antialias=True)
        return x[:, :, self.y0 : self.y0 + self.crop, self.x0 : self.x0 + self.crop]


def check_sizes(resize: int, crop: int, resolution: int) -> None:
    """ValueError unless 0 < resolution <= crop <= resize, said in the settings' names (the
    extractors call the resolution ``out``; a resolution of 0 or less shows in the values)."""
    if not 0 < resolution <= crop <= resize:
        raise ValueError(f"need resolution <= crop <= resize, got resolution={resolution} crop={crop} resize={resize}")


class FeatureExtractor(ABC):
    """Image uint8 (H, W, 3) -> float32 features (C, out, out) at the prediction resolution."""

    feature_dim: int

    def __init__(self, resize: int = 224, crop: int = 224, out: int = 56):
        check_sizes(resize, crop, out)
        self.resize, self.crop, self.out = resize, crop, out

    def geometry(self, in_h: int, in_w: int) -> Geometry:
        return Geometry.of(in_h, in_w, self.resize, self.crop, self.out)

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected a uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
        x = self.geometry(image.shape[0], image.shape[1]).crop_image(image)
        feats = self.extract(x)
        return feats[0].float().contiguous().numpy()

    @abstractmethod
    def extract(self, x: torch.Tensor) -> torch.Tensor:
        """(1, 3, crop, crop) in [0, 1] -> (1, feature_dim, out, out)."""


def _blur_radius(sigma: float) -> int:
    return max(1, int(round(3 * sigma)))


def _gaussian_kernel(sigma: float) -> torch.Tensor:
    r = _blur_radius(sigma)
    t = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return k / k.sum()


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of every channel, reflect-padded."""
    k = _gaussian_kernel(sigma)
    c, r = x.shape[1], (k.numel() - 1) // 2
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def rgb_to_lab(rgb: torch.Tensor) -> torch.Tensor:
    """sRGB (B, 3, H, W) in [0, 1] -> CIE Lab (D65), L in [0, 100], a and b roughly [-100, 100]."""
    lin = torch.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = torch.tensor(
        [
            [0.4124 / 0.95047, 0.3576 / 0.95047, 0.1805 / 0.95047],
            [0.2126, 0.7152, 0.0722],
            [0.0193 / 1.08883, 0.1192 / 1.08883, 0.9505 / 1.08883],
        ]
    )
    xyz = torch.einsum("ij,bjhw->bihw", m, lin)
    eps = 216 / 24389
    f = torch.where(xyz > eps, xyz.clamp_min(eps) ** (1 / 3), (24389 / 27 * xyz + 16) / 116)
    return torch.stack((116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])), dim=1)


class FilterBankExtractor(FeatureExtractor):
    """Weight-free colour and texture statistics of each output pixel's neighbourhood.

    Per pixel of the crop: CIE Lab colour, oriented gradient energies of L in four directions at
    two scales, and band-pass (difference of Gaussians) energies of L at three scales. They are
    averaged down to the output grid and smoothed with a Gaussian of one output pixel. Energies
    are log-compressed (textures differ by decades).

    Texture enters at a tenth of colour's scale, a choice measured on rendered outdoor frames
    (the proxy of bench/bench_inference.py): in the simulator's renderer, magnified texels and
    material edges make texture energy vary more within a material than between the walked
    materials and the rest, and at full weight it dominated the reconstruction error (GMM mask
    IoU 0.70 instead of 0.79, best-threshold IoU 0.87 instead of 0.91). Kept small, it still
    separates look-alike colours for the prediction head. A wider context (sigma 2.5) did no better.
    """

    CONTEXT_SIGMA = 1.0  # output pixels
    DOG_SIGMAS = (1.0, 2.0, 4.0)  # crop pixels: each band is G(s) - G(2s)
    # Fixed scalings bring colour to about unit range; texture then enters at TEXTURE_WEIGHT.
    LAB_SCALE = torch.tensor([1 / 50.0, 1 / 40.0, 1 / 40.0]).view(1, 3, 1, 1)
    LAB_OFFSET = torch.tensor([-1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    LOG_FLOOR = 1e-3  # (L/100)^2 units: below it a surface counts as untextured
    LOG_CENTRE, LOG_SCALE = -5.0, 2.5
    TEXTURE_WEIGHT = 0.1

    def __init__(self, resize: int = 224, crop: int = 224, out: int = 56):
        super().__init__(resize, crop, out)
        # Reflect padding needs each blur's radius below the size it pads.
        for size, sigma, what in ((crop, 2 * self.DOG_SIGMAS[-1], "crop"), (out, self.CONTEXT_SIGMA, "out")):
            if size <= _blur_radius(sigma):
                raise ValueError(
                    f"{what} {size} must exceed {_blur_radius(sigma)}, the filter bank's blur radius there"
                )
        self.feature_dim = 3 + 8 + len(self.DOG_SIGMAS)
        # Sobel derivatives and their 45-degree combinations give four orientations.
        sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
        self._derivatives = torch.stack((sobel, sobel.T))[:, None]

    def _oriented_energy(self, lum: torch.Tensor) -> torch.Tensor:
        g = F.conv2d(F.pad(lum, (1, 1, 1, 1), mode="reflect"), self._derivatives)
        gx, gy = g[:, :1], g[:, 1:]
        return torch.cat((gx * gx, gy * gy, 0.5 * (gx + gy) ** 2, 0.5 * (gx - gy) ** 2), dim=1)

    def _pool(self, t: torch.Tensor) -> torch.Tensor:
        k = self.crop // self.out
        pooled = F.avg_pool2d(t, k) if k * self.out == self.crop else F.adaptive_avg_pool2d(t, self.out)
        return _blur(pooled, self.CONTEXT_SIGMA)

    def extract(self, x: torch.Tensor) -> torch.Tensor:
        lab = rgb_to_lab(x)
        lum = lab[:, :1] / 100.0
        fine = self._oriented_energy(lum)
        # To the crop's own size: an odd crop loses a row and column to the 2x pooling.
        coarse = F.interpolate(self._oriented_energy(F.avg_pool2d(lum, 2)), size=lum.shape[-2:], mode="nearest")
        blurred = [_blur(lum, s) for s in (*self.DOG_SIGMAS, 2 * self.DOG_SIGMAS[-1])]
        dog = torch.cat([(a - b) ** 2 for a, b in zip(blurred[:-1], blurred[1:], strict=True)], dim=1)
        energy = self._pool(torch.cat((fine, coarse, dog), dim=1))
        texture = (torch.log(energy + self.LOG_FLOOR) - self.LOG_CENTRE) / self.LOG_SCALE
        return torch.cat((self._pool(lab * self.LAB_SCALE + self.LAB_OFFSET), self.TEXTURE_WEIGHT * texture), dim=1)


IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


class Dinov2Extractor(FeatureExtractor):
    """DINOv2 patch tokens (x_norm_patchtokens), bilinearly upsampled to the output grid.

    The crop must be a multiple of the patch size (14): 224 gives a 16 x 16 token grid.
    """

    def __init__(self, backbone: torch.nn.Module, resize: int = 224, crop: int = 224, out: int = 56):
        super().__init__(resize, crop, out)
        patch = backbone.patch_size
        if crop % patch:
            raise ValueError(f"crop {crop} must be a multiple of the DINOv2 patch size {patch}")
        self.backbone = backbone.eval()
        self.feature_dim = backbone.embed_dim

    def extract(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.backbone.patch_tokens((x - IMAGENET_MEAN) / IMAGENET_STD)
        g = self.crop // self.backbone.patch_size
        grid = tokens.transpose(1, 2).reshape(1, self.feature_dim, g, g)
        # align_corners=False puts token i at the centre of patch i, matching the crop geometry.
        return F.interpolate(grid, size=(self.out, self.out), mode="bilinear", align_corners=False)
