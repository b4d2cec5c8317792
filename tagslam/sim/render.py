"""Images of fiducial markers: OpenCV's real marker bitmaps warped in by the exact projection.

Per frame (:meth:`MarkerRenderer.render`):

1. An *ideal pinhole* canvas (same K as the camera, no distortion) holds the wall's reflectance:
   a static, seeded low-frequency texture, so that the background is not flat.
2. Every tag is drawn by a homography from its bitmap (``cv2.aruco.generateImageMarker`` plus a
   white quiet zone of ``quiet_zone_cells``) into the canvas. Only the tag's bounding box is
   warped, at ``supersample`` x resolution, from the bitmap enlarged to about one bitmap pixel
   per supersampled pixel (a mip level; bilinear lookup), then box-averaged (``INTER_AREA``)
   back to 1x together with a coverage channel: (nearly) the exact area coverage of each pixel,
   composited over the wall. Edges land at continuous sub-pixel positions (~0.02 px).
3. The lens distortion is applied exactly with ``cv2.remap``: a map, computed once per camera,
   gives for each *distorted* output pixel the ideal pinhole pixel it sees
   (:meth:`CameraModel.undistort_pixels`). The canvas is padded so that it covers that map.
4. Optics blur (Gaussian, ``blur_sigma`` px), then lighting: exposure times a per-frame gain and
   offset that drift smoothly with the stamp, a slowly turning linear gradient and vignetting.
5. Sensor noise: Gaussian with variance ``noise_sigma^2 + shot_noise * I`` (grey levels^2,
   signal-dependent shot noise). The Gaussian field is a seeded noise bank drawn once, read at a
   random offset per frame (drawing 300k normals per frame costs more than the rest together).
6. 8-bit grayscale; :meth:`MarkerRenderer.encode` gives PNG, or JPEG when ``jpeg_quality`` is set.

Geometry: camera = OpenCV optical frame; tag frame origin at the centre of the black square,
x right, y up, z out of the face; ``size`` is the edge of the black square (m). The bitmap's
top-left corner is tag point (-s/2, +s/2), so OpenCV's ArucoDetector reports corners in the
order (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).

Tags with a corner (of the quiet zone) behind the near plane, or seen more obliquely than
``max_view_angle_deg``, are not drawn. There is no occlusion between tags: the caller passes
only tags that are not hidden by the scene.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.detection.aruco import aruco_dictionary

log = logging.getLogger(__name__)

_NEAR_M = 0.02
_NOISE_BANK_SCALE = 2  # the noise bank is this many times the image size along each axis
_MAX_PATCH_PX = 1_200_000  # supersampled pixels per tag patch before supersampling is reduced


@dataclass
class RenderOptions:
    """How images look. Reflectances are in [0, 1]; grey levels in [0, 255]."""

    supersample: int = 4
    quiet_zone_cells: int = 1
    black: float = 0.05
    white: float = 0.85
    wall: float = 0.55
    wall_texture: float = 0.06
    exposure: float = 260.0
    gain_drift: float = 0.12
    offset_drift: float = 4.0
    lighting_period_s: float = 20.0
    gradient: float = 0.15
    vignetting: float = 0.25
    blur_sigma: float = 0.7
    noise_sigma: float = 2.0
    shot_noise: float = 0.015
    max_view_angle_deg: float = 80.0
    jpeg_quality: int | None = None

    def check(self, where: str = "render") -> None:
        """Raise ValueError naming the field (``where.field``) of the first bad value."""
        checks: list[tuple[str, bool]] = [
            ("supersample", 1 <= self.supersample <= 8),
            ("quiet_zone_cells", 0 <= self.quiet_zone_cells <= 8),
            ("black", 0.0 <= self.black <= 1.0),
            ("white", 0.0 <= self.white <= 1.0 and self.white > self.black),
            ("wall", 0.0 <= self.wall <= 1.0),
            ("wall_texture", 0.0 <= self.wall_texture <= 0.5),
            ("exposure", self.exposure > 0),
            ("gain_drift", 0.0 <= self.gain_drift < 1.0),
            ("offset_drift", self.offset_drift >= 0),
            ("lighting_period_s", self.lighting_period_s > 0),
            ("gradient", 0.0 <= self.gradient < 1.0),
            ("vignetting", 0.0 <= self.vignetting < 1.0),
            ("blur_sigma", self.blur_sigma >= 0),
            ("noise_sigma", self.noise_sigma >= 0),
            ("shot_noise", self.shot_noise >= 0),
            ("max_view_angle_deg", 0 < self.max_view_angle_deg < 90),
            ("jpeg_quality", self.jpeg_quality is None or 1 <= self.jpeg_quality <= 100),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError(f"{where}.{name}: value {getattr(self, name)!r} is out of range")


class MarkerRenderer:
    """Renders 8-bit images of tags for one camera and one tag family.

    ``seed`` fixes the wall texture, the noise bank and the lighting drift; per-frame sensor
    noise comes from the generator passed to :meth:`render`. ``border_bits`` is the black
    border's width in cells (2 for a Kalibr AprilGrid's tags); ``size`` stays the black square's
    edge, so a wider border leaves smaller bits.
    """

    def __init__(
        self,
        camera: CameraModel,
        family: str,
        options: RenderOptions | None = None,
        seed: int | np.random.SeedSequence = 0,
        border_bits: int = 1,
    ) -> None:
        if border_bits not in (1, 2, 3):
            raise ValueError(f"render: border_bits must be 1, 2 or 3, got {border_bits!r}")
        self.camera = camera
        self.family = family
        self.options = options or RenderOptions()
        self.options.check()
        self._dictionary = aruco_dictionary(family)
        self.border_bits = int(border_bits)
        self._cells = int(self._dictionary.markerSize) + 2 * self.border_bits  # bits + border
        self._bitmaps: dict[tuple[int, int], np.ndarray] = {}
        self._ones: dict[int, np.ndarray] = {}
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        rng_texture, rng_noise, rng_light = (np.random.default_rng(s) for s in ss.spawn(3))
        self._build_distortion_map()
        self._build_background(rng_texture)
        self._build_illumination()
        self._build_noise_bank(rng_noise)
        # Lighting drift: a sum of three sinusoids per quantity, with seeded phases.
        self._light_phases = rng_light.uniform(0.0, 2.0 * np.pi, size=(3, 3))
        self._gradient_angle0 = float(rng_light.uniform(0.0, 2.0 * np.pi))

    # --- setup --------------------------------------------------------------------------------

    def _build_distortion_map(self) -> None:
        cam = self.camera
        u, v = np.meshgrid(
            np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64)
        )
        uv_ideal = cam.undistort_pixels(np.stack([u.ravel(), v.ravel()], axis=1))
        lo = np.floor(uv_ideal.min(axis=0)) - 3
        hi = np.ceil(uv_ideal.max(axis=0)) + 3
        # The ideal canvas spans at least the image itself, and what the distorted pixels see.
        lo = np.minimum(lo, 0.0)
        hi = np.maximum(hi, [cam.width - 1, cam.height - 1])
        self._x0, self._y0 = float(lo[0]), float(lo[1])
        self._canvas_w = int(hi[0] - lo[0]) + 1
        self._canvas_h = int(hi[1] - lo[1]) + 1
        self._map_x = (uv_ideal[:, 0] - self._x0).reshape(cam.height, cam.width).astype(np.float32)
        self._map_y = (uv_ideal[:, 1] - self._y0).reshape(cam.height, cam.width).astype(np.float32)
        # Canvas intrinsics: the camera's K, shifted by the canvas origin.
        self._K_canvas = np.array(
            [[cam.fx, 0.0, cam.cx - self._x0], [0.0, cam.fy, cam.cy - self._y0], [0.0, 0.0, 1.0]]
        )

    def _build_background(self, rng: np.random.Generator) -> None:
        o = self.options
        h, w = self._canvas_h, self._canvas_w
        tex = np.zeros((h, w), np.float32)
        # Blotches at three scales plus a fine grain, like painted plaster.
        for cell, weight in ((64, 1.0), (16, 0.5), (4, 0.25)):
            small = rng.standard_normal((h // cell + 2, w // cell + 2)).astype(np.float32)
            tex += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        tex += 0.15 * rng.standard_normal((h, w)).astype(np.float32)
        tex *= o.wall_texture / max(float(tex.std()), 1e-6)
        self._background = np.clip(o.wall + tex, 0.02, 0.98).astype(np.float32)

    def _build_illumination(self) -> None:
        cam = self.camera
        x = (np.arange(cam.width, dtype=np.float32) - cam.cx) / cam.width
        y = (np.arange(cam.height, dtype=np.float32) - cam.cy) / cam.height
        X, Y = np.meshgrid(x, y)
        r2 = (X * X + Y * Y) / 0.5  # 1 at the image corners
        self._vignette = (1.0 - self.options.vignetting * r2).astype(np.float32)
        self._vx = (self._vignette * X).astype(np.float32)
        self._vy = (self._vignette * Y).astype(np.float32)

    def _build_noise_bank(self, rng: np.random.Generator) -> None:
        h, w = self.camera.height, self.camera.width
        self._noise_bank = rng.standard_normal(
            (_NOISE_BANK_SCALE * h, _NOISE_BANK_SCALE * w), dtype=np.float32
        )

    def bitmap(self, tag_id: int, px_per_cell: int = 1) -> np.ndarray:
        """The tag's reflectance with its quiet zone (float32, square), ``px_per_cell`` px a cell.

        Larger sizes are exact nearest-neighbour copies of the bit grid.
        """
        key = (tag_id, px_per_cell)
        bm = self._bitmaps.get(key)
        if bm is None:
            if px_per_cell == 1:
                o = self.options
                marker = cv2.aruco.generateImageMarker(
                    self._dictionary, int(tag_id), self._cells, borderBits=self.border_bits
                )
                q = o.quiet_zone_cells
                marker = cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
                bm = np.where(marker > 127, o.white, o.black).astype(np.float32)
            else:
                base = self.bitmap(tag_id, 1)
                n = base.shape[0] * px_per_cell
                bm = cv2.resize(base, (n, n), interpolation=cv2.INTER_NEAREST)
            self._bitmaps[key] = bm
        return bm

    def _coverage(self, n: int) -> np.ndarray:
        cov = self._ones.get(n)
        if cov is None:
            cov = self._ones[n] = np.ones((n, n), np.float32)
        return cov

    # --- per frame ----------------------------------------------------------------------------

    def lighting(self, stamp: float) -> tuple[float, float, float]:
        """``(gain, offset_grey, gradient_angle_rad)`` at ``stamp`` (s): smooth, seeded drift."""
        o = self.options
        t = 2.0 * np.pi * stamp / o.lighting_period_s
        freqs = np.array([1.0, 1.7, 2.9])  # periods of lighting_period_s and shorter
        waves = np.sin(freqs[None, :] * t + self._light_phases).sum(axis=1) / 3.0
        gain = 1.0 + o.gain_drift * float(waves[0])
        offset = o.offset_drift * float(waves[1])
        angle = self._gradient_angle0 + 0.5 * np.pi * float(waves[2])
        return gain, offset, angle

    def render_reflectance(
        self, tag_ids: np.ndarray, sizes: np.ndarray, T_cam_tag: np.ndarray
    ) -> np.ndarray:
        """The distorted image of reflectances (float32 HxW), before optics, lighting and noise.

        ``tag_ids`` (N,), ``sizes`` (N,) m, ``T_cam_tag`` (N, 4, 4).
        """
        canvas = self._background.copy()
        for tag_id, size, T in zip(*self._cull(tag_ids, sizes, T_cam_tag)):
            self._draw_tag(canvas, int(tag_id), float(size), T)
        return cv2.remap(
            canvas,
            self._map_x,
            self._map_y,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def render(
        self,
        tag_ids: np.ndarray,
        sizes: np.ndarray,
        T_cam_tag: np.ndarray,
        stamp: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """An 8-bit grayscale image (HxW uint8) of the tags; ``rng=None`` renders without noise."""
        o = self.options
        img = self.render_reflectance(tag_ids, sizes, T_cam_tag)
        if o.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), o.blur_sigma)
        gain, offset, angle = self.lighting(stamp)
        # Irradiance = exposure * gain * vignette * (1 + gradient . (x, y)) * reflectance + offset,
        # written as a V + b VX + c VY with OpenCV's element-wise ops (numpy's cost 3x more).
        a = o.exposure * gain
        b = a * o.gradient * float(np.cos(angle))
        c = a * o.gradient * float(np.sin(angle))
        illum = cv2.scaleAdd(self._vignette, a, cv2.addWeighted(self._vx, b, self._vy, c, 0.0))
        img = cv2.add(cv2.multiply(img, illum), float(offset))
        if rng is not None and (o.noise_sigma > 0 or o.shot_noise > 0):
            h, w = img.shape
            dy = int(rng.integers(0, self._noise_bank.shape[0] - h + 1))
            dx = int(rng.integers(0, self._noise_bank.shape[1] - w + 1))
            noise = np.ascontiguousarray(self._noise_bank[dy : dy + h, dx : dx + w])
            if o.shot_noise > 0:
                signal = cv2.max(img, 0.0)
                sigma = cv2.sqrt(
                    cv2.addWeighted(signal, o.shot_noise, signal, 0.0, o.noise_sigma**2)
                )
                img = cv2.add(img, cv2.multiply(noise, sigma))
            else:
                img = cv2.scaleAdd(noise, o.noise_sigma, img)
        # Round to nearest and saturate (negative values were clipped to 0 first).
        return cv2.convertScaleAbs(cv2.max(img, 0.0))

    def encode(self, image: np.ndarray) -> tuple[bytes, str]:
        """``(file bytes, extension)``: PNG, or JPEG at ``jpeg_quality`` when that is set."""
        q = self.options.jpeg_quality
        if q is None:
            # Sensor noise defeats LZ77 matching: Huffman coding alone is smaller and 2x faster.
            params = [
                cv2.IMWRITE_PNG_COMPRESSION,
                1,
                cv2.IMWRITE_PNG_STRATEGY,
                cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
            ]
            ok, buf = cv2.imencode(".png", image, params)
            ext = ".png"
        else:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
            ext = ".jpg"
        if not ok:
            raise RuntimeError(f"OpenCV could not encode a {ext} image")
        return buf.tobytes(), ext

    @property
    def extension(self) -> str:
        return ".png" if self.options.jpeg_quality is None else ".jpg"

    # --- internals ----------------------------------------------------------------------------

    def _outer_half(self, sizes: np.ndarray) -> np.ndarray:
        return sizes * (0.5 + self.options.quiet_zone_cells / self._cells)

    def _cull(
        self, tag_ids: np.ndarray, sizes: np.ndarray, T_cam_tag: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tags worth drawing: quiet zone fully in front, not grazing, bounding box on the
        canvas."""
        tag_ids = np.asarray(tag_ids).reshape(-1)
        sizes = np.asarray(sizes, dtype=np.float64).reshape(-1)
        T = np.asarray(T_cam_tag, dtype=np.float64).reshape(-1, 4, 4)
        if len(tag_ids) == 0:
            return tag_ids, sizes, T
        h = self._outer_half(sizes)
        signs = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], dtype=np.float64)
        corners = signs[None] * h[:, None, None]  # (N, 4, 2) tag-plane points
        p = (
            np.einsum("nij,nkj->nki", T[:, :3, :2], corners) + T[:, None, :3, 3]
        )  # (N, 4, 3) camera frame
        t = T[:, :3, 3]
        dist = np.linalg.norm(t, axis=1)
        cos_view = np.einsum("ni,ni->n", T[:, :3, 2], -t) / np.maximum(dist, 1e-12)
        cos_max = np.cos(np.radians(self.options.max_view_angle_deg))
        ok = (p[..., 2] > _NEAR_M).all(axis=1) & (cos_view > cos_max)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[..., :2] / p[..., 2:3]
        u = self._K_canvas[0, 0] * uv[..., 0] + self._K_canvas[0, 2]
        v = self._K_canvas[1, 1] * uv[..., 1] + self._K_canvas[1, 2]
        ok &= (u.max(axis=1) >= 0) & (u.min(axis=1) <= self._canvas_w - 1)
        ok &= (v.max(axis=1) >= 0) & (v.min(axis=1) <= self._canvas_h - 1)
        return tag_ids[ok], sizes[ok], T[ok]

    def _draw_tag(
        self, canvas: np.ndarray, tag_id: int, size: float, T_cam_tag: np.ndarray
    ) -> None:
        o = self.options
        q = o.quiet_zone_cells
        cell = size / self._cells
        n_cells = self._cells + 2 * q
        R, t = T_cam_tag[:3, :3], T_cam_tag[:3, 3]
        H_canvas_tag = self._K_canvas @ np.array([R[:, 0], R[:, 1], t]).T
        # Outline of the bitmap (quiet zone included) on the canvas.
        h = 0.5 * n_cells * cell
        outline = (
            np.array([[-h, h, 1.0], [h, h, 1.0], [h, -h, 1.0], [-h, -h, 1.0]]) @ H_canvas_tag.T
        )
        xy = outline[:, :2] / outline[:, 2:3]
        x0 = max(int(np.floor(xy[:, 0].min())) - 1, 0)
        y0 = max(int(np.floor(xy[:, 1].min())) - 1, 0)
        x1 = min(int(np.ceil(xy[:, 0].max())) + 2, self._canvas_w)
        y1 = min(int(np.ceil(xy[:, 1].max())) + 2, self._canvas_h)
        bw, bh = x1 - x0, y1 - y0
        if bw <= 0 or bh <= 0:
            return
        ss = o.supersample
        while ss > 1 and bw * bh * ss * ss > _MAX_PATCH_PX:
            ss -= 1
        # Bitmap resolution about one bitmap pixel per supersampled pixel (a mip level): the
        # bilinear ramp of each edge is then about one supersampled pixel wide and centred on
        # the exact edge, so edges land at continuous sub-pixel positions.
        (xa, ya), (xb, yb), (xc, yc), (xd, yd) = xy
        # Area of the quad: half the cross product of its diagonals.
        quad_area = 0.5 * abs((xc - xa) * (yd - yb) - (xd - xb) * (yc - ya))
        cell_ss = np.sqrt(quad_area) / n_cells * ss
        k = int(np.clip(2 ** np.round(np.log2(max(cell_ss, 1.0))), 1, 32))
        bm = self.bitmap(tag_id, k)
        # Bitmap pixel (x_b, y_b) -> tag plane (X, Y): pixel centres at integers, the black square
        # spanning [k q - 0.5, k (q + cells) - 0.5]; y_b runs down, Y up.
        c = cell / k
        A = np.array(
            [
                [c, 0.0, -(k * q - 0.5) * c - 0.5 * size],
                [0.0, -c, (k * q - 0.5) * c + 0.5 * size],
                [0.0, 0.0, 1.0],
            ]
        )
        H_canvas_bitmap = H_canvas_tag @ A
        # Canvas pixel c -> supersampled patch pixel (c - x0 + 0.5) * ss - 0.5 (pixel centres).
        S = np.array(
            [[ss, 0.0, (0.5 - x0) * ss - 0.5], [0.0, ss, (0.5 - y0) * ss - 0.5], [0.0, 0.0, 1.0]]
        )
        M = S @ H_canvas_bitmap
        size_ss = (bw * ss, bh * ss)
        # Two single-channel warps: OpenCV's 2-channel float warp is several times slower. The
        # value is premultiplied by coverage because the border is 0.
        value, alpha = (
            cv2.warpPerspective(
                src,
                M,
                size_ss,
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0.0,
            )
            for src in (bm, self._coverage(bm.shape[0]))
        )
        if ss > 1:
            value = cv2.resize(value, (bw, bh), interpolation=cv2.INTER_AREA)
            alpha = cv2.resize(alpha, (bw, bh), interpolation=cv2.INTER_AREA)
        roi = canvas[y0:y1, x0:x1]
        roi *= 1.0 - alpha
        roi += value
