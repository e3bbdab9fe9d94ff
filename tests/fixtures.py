"""Tiny datasets written in the real on-disk formats, and the frames a correct reader must give back.

Each writer puts a few small frames under `root` (smooth random colour, so JPEG changes it little; depth
quantised to the format's units with some missing pixels; random rigid camera-to-world poses in OpenCV axes)
and returns the list of `Frame`s it wrote, in reading order. Poses go through the formats' own conventions
(quaternions, nerfstudio axes), written here with SciPy and explicit axis swaps rather than warpgs code.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from warpgs.config import Intrinsics
from warpgs.sources.frame import Frame, intrinsics_matrix

__all__ = [
    "smooth_rgb", "quantised_depth", "random_pose", "pinhole", "intrinsics_config",
    "write_replica", "write_tum", "write_redwood", "write_scannetpp_dslr", "write_scannetpp_iphone",
]

TUM_START = 1305031102.175304  # a timestamp of the size TUM uses, to exercise float64 association


def smooth_rgb(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """HxWx3 uint8 RGB varying slowly across the image (bilinear blow-up of a 3x4 grid of random colours)."""
    grid = rng.integers(20, 236, size=(3, 4, 3)).astype(np.float32)
    return np.clip(cv2.resize(grid, (width, height), interpolation=cv2.INTER_LINEAR), 0, 255).round().astype(np.uint8)


def quantised_depth(rng: np.random.Generator, width: int, height: int, scale: float):
    """(uint16 units, float32 metres) depth in 0.5-4 m with about 10 % missing (0) pixels."""
    units = np.round(rng.uniform(0.5, 4.0, size=(height, width)) * scale).astype(np.uint16)
    units[rng.random((height, width)) < 0.1] = 0
    return units, units.astype(np.float32) / np.float32(scale)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A random rigid 4x4 camera-to-world transform (rotation uniform, translation within 2 m)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-2.0, 2.0, size=3)
    return T


def pinhole(width: int, height: int) -> np.ndarray:
    """A plausible K for a small test image: 60-degree-ish field of view, centred principal point."""
    return intrinsics_matrix(1.1 * width, 1.1 * width, (width - 1) / 2, (height - 1) / 2)


def intrinsics_config(frame: Frame) -> Intrinsics:
    """The source.intrinsics override that makes a reader report `frame.K`."""
    K = frame.K
    return Intrinsics(width=frame.width, height=frame.height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])


def _write_image(path: Path, rgb: np.ndarray):
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444] if path.suffix.lower() == ".jpg" else []
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), params)


def _write_depth(path: Path, units: np.ndarray):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), units)


def _rows(T: np.ndarray) -> list[str]:
    return [" ".join(f"{v:.17g}" for v in row) for row in T]


def _frames(rng, n, width, height, scale, K):
    """n truth frames (rgb as float, depth units and metres, pose) before any format-specific naming."""
    frames = []
    for i in range(n):
        rgb = smooth_rgb(rng, width, height)
        units, metres = quantised_depth(rng, width, height, scale)
        frames.append((rgb, units, Frame(index=i, timestamp=0.0, rgb=rgb.astype(np.float32) / 255, depth=metres,
                                         K=K.copy(), T_wc=random_pose(rng))))
    return frames


def write_replica(root: Path, n: int = 4, width: int = 32, height: int = 24, seed: int = 0,
                  K: np.ndarray | None = None) -> list[Frame]:
    """NICE-SLAM Replica: results/frame%06d.jpg, results/depth%06d.png (6553.5 units/m), traj.txt."""
    rng = np.random.default_rng(seed)
    out = []
    for i, (rgb, units, f) in enumerate(_frames(rng, n, width, height, 6553.5, pinhole(width, height) if K is None else K)):
        rgb_path, depth_path = root / "results" / f"frame{i:06d}.jpg", root / "results" / f"depth{i:06d}.png"
        _write_image(rgb_path, rgb)
        _write_depth(depth_path, units)
        f.timestamp, f.files = i / 30.0, (str(rgb_path), str(depth_path))
        out.append(f)
    (root / "traj.txt").write_text("".join(" ".join(_rows(f.T_wc)) + "\n" for f in out))
    return out


def write_tum(root: Path, n: int = 4, width: int = 32, height: int = 24, seed: int = 0,
              K: np.ndarray | None = None) -> list[Frame]:
    """TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt and PNGs (depth 5000 units/m).

    Streams are jittered against each other as in the real recordings. Besides the n frames that must be
    read back, it writes one depth image whose colour image is 0.025 s away (must be dropped), one colour image
    with no depth, and ground-truth poses halfway between frames (must not be chosen over the closer ones).
    """
    rng = np.random.default_rng(seed)
    header = "# {}\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp {}\n"
    rgb_lines, depth_lines, gt_lines = [], [], []

    def add_pose(t, T):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # (x, y, z, w)
        q = q if rng.random() < 0.5 else -q  # both signs are the same rotation
        gt_lines.append((t, f"{t:.4f} " + " ".join(f"{v:.17g}" for v in (*T[:3, 3], *q))))

    out = []
    truth = _frames(rng, n + 1, width, height, 5000.0, pinhole(width, height) if K is None else K)
    for i, (rgb, units, f) in enumerate(truth):
        t_depth = round(TUM_START + i / 30.0, 6)  # as written in depth.txt
        unmatched = i == n
        t_rgb = round(t_depth + (0.025 if unmatched else rng.uniform(-0.008, 0.008)), 6)
        rgb_path, depth_path = root / "rgb" / f"{t_rgb:.6f}.png", root / "depth" / f"{t_depth:.6f}.png"
        _write_image(rgb_path, rgb)
        _write_depth(depth_path, units)
        rgb_lines.append((t_rgb, f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png"))
        depth_lines.append((t_depth, f"{t_depth:.6f} depth/{t_depth:.6f}.png"))
        add_pose(round(t_depth + rng.uniform(-0.004, 0.004), 4), f.T_wc)
        add_pose(round(t_depth + 0.5 / 30.0, 4), random_pose(rng))
        if not unmatched:
            f.timestamp, f.files = t_depth, (str(rgb_path), str(depth_path))
            out.append(f)
    t_lonely = TUM_START - 0.1
    _write_image(root / "rgb" / f"{t_lonely:.6f}.png", truth[0][0])
    rgb_lines.append((t_lonely, f"{t_lonely:.6f} rgb/{t_lonely:.6f}.png"))
    for name, lines, columns in (("rgb.txt", rgb_lines, "filename"), ("depth.txt", depth_lines, "filename"),
                                 ("groundtruth.txt", gt_lines, "tx ty tz qx qy qz qw")):
        body = "".join(line + "\n" for _, line in sorted(lines))
        (root / name).write_text(header.format(name, columns) + body)
    return out


def write_redwood(root: Path, n: int = 4, width: int = 32, height: int = 24, seed: int = 0,
                  colour_folder: str = "image", ext: str = ".png", camera_file: str | None = "camera.json",
                  first_id: int = 0, K: np.ndarray | None = None) -> list[Frame]:
    """Redwood / ICL-NUIM: trajectory.log, <colour_folder>/%05d<ext>, depth/%05d.png (mm), optional camera JSON."""
    rng = np.random.default_rng(seed)
    K = pinhole(width, height) if K is None else K
    out, log = [], []
    for i, (rgb, units, f) in enumerate(_frames(rng, n, width, height, 1000.0, K)):
        frame_id = first_id + i
        rgb_path, depth_path = root / colour_folder / f"{frame_id:05d}{ext}", root / "depth" / f"{frame_id:05d}.png"
        _write_image(rgb_path, rgb)
        _write_depth(depth_path, units)
        log += [f"{frame_id} {frame_id} {frame_id + 1}", *_rows(f.T_wc)]
        f.timestamp, f.files = frame_id / 30.0, (str(rgb_path), str(depth_path))
        out.append(f)
    (root / "trajectory.log").write_text("\n".join(log) + "\n")
    if camera_file:
        (root / camera_file).write_text(json.dumps(
            {"width": width, "height": height, "intrinsic_matrix": K.T.reshape(-1).tolist()}, indent="\t"))
    return out


def _nerfstudio_from_opencv(T_wc: np.ndarray) -> np.ndarray:
    """What nerfstudio's COLMAP import stores for an OpenCV camera-to-world pose."""
    c2w = T_wc.copy()
    c2w[0:3, 1:3] *= -1  # camera y down / z forward -> y up / z backward
    c2w = c2w[[1, 0, 2, 3], :]  # world x <-> y
    c2w[2, :] *= -1  # world z negated
    return c2w


def write_scannetpp_dslr(root: Path, n: int = 4, width: int = 32, height: int = 24, seed: int = 0) -> list[Frame]:
    """ScanNet++ DSLR after undistortion: dslr/nerfstudio/transforms_undistorted.json, dslr/undistorted_images/
    DSC%05d.JPG and dslr/undistorted_depths/DSC%05d.png (mm). The JSON lists frames out of order and splits
    them between `frames` and `test_frames`, as the release does; reading order is by file name."""
    rng = np.random.default_rng(seed)
    K = intrinsics_matrix(0.9 * width, 0.95 * width, width / 2 + 0.3, height / 2 - 0.2)
    dslr = root / "dslr"
    out, entries = [], []
    for i, (rgb, units, f) in enumerate(_frames(rng, n, width, height, 1000.0, K)):
        name = f"DSC{100 + i:05d}.JPG"
        rgb_path, depth_path = dslr / "undistorted_images" / name, dslr / "undistorted_depths" / f"DSC{100 + i:05d}.png"
        _write_image(rgb_path, rgb)
        _write_depth(depth_path, units)
        entries.append({"file_path": name, "transform_matrix": _nerfstudio_from_opencv(f.T_wc).tolist(),
                        "mask_path": name.replace(".JPG", ".png"), "is_bad": False})
        f.timestamp, f.files = float(i), (str(rgb_path), str(depth_path))
        out.append(f)
    order = rng.permutation(n)
    meta = {"camera_model": "PINHOLE", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
            "w": width, "h": height, "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0, "has_mask": True,
            "frames": [entries[j] for j in order[: n - 1]], "test_frames": [entries[j] for j in order[n - 1:]]}
    (dslr / "nerfstudio").mkdir(parents=True, exist_ok=True)
    (dslr / "nerfstudio" / "transforms_undistorted.json").write_text(json.dumps(meta, indent=4))
    return out


def write_scannetpp_iphone(root: Path, n: int = 4, width: int = 32, height: int = 24, seed: int = 0,
                           colour_factor: int = 2) -> list[Frame]:
    """ScanNet++ iPhone: iphone/pose_intrinsic_imu.json, iphone/rgb/frame_%06d.jpg at `colour_factor` times the
    depth size, iphone/depth/frame_%06d.png (mm). Frames are numbered 0, 10, 20, ... as when colour is
    extracted for a subset; the JSON also holds a frame with no images, which must not be read.
    Truth colour is the full-size image shrunk with INTER_AREA, truth K the full-size K scaled to depth size."""
    rng = np.random.default_rng(seed)
    cw, ch = width * colour_factor, height * colour_factor
    K_full = intrinsics_matrix(0.8 * cw, 0.8 * cw, cw / 2 - 0.5 + 1.0, ch / 2 - 0.5 - 2.0)
    s = 1.0 / colour_factor
    # the pixel whose centre is at colour coordinate u covers depth coordinate (u + 0.5) * s - 0.5
    K_depth = intrinsics_matrix(K_full[0, 0] * s, K_full[1, 1] * s, K_full[0, 2] * s + (s - 1) / 2,
                                K_full[1, 2] * s + (s - 1) / 2)
    iphone = root / "iphone"
    out, meta = [], {}
    for i, (_, units, f) in enumerate(_frames(rng, n, width, height, 1000.0, K_depth)):
        key = f"frame_{10 * i:06d}"
        rgb_full = smooth_rgb(rng, cw, ch)
        rgb_path, depth_path = iphone / "rgb" / f"{key}.jpg", iphone / "depth" / f"{key}.png"
        _write_image(rgb_path, rgb_full)
        _write_depth(depth_path, units)
        meta[key] = {"timestamp": 1234.5 + i / 6.0, "intrinsic": K_full.tolist(), "pose": np.eye(4).tolist(),
                     "aligned_pose": f.T_wc.tolist(), "imu": {}}
        f.rgb = cv2.resize(rgb_full.astype(np.float32) / 255, (width, height), interpolation=cv2.INTER_AREA)
        f.timestamp, f.files = 1234.5 + i / 6.0, (str(rgb_path), str(depth_path))
        out.append(f)
    meta["frame_000005"] = {"timestamp": 0.0, "intrinsic": K_full.tolist(), "aligned_pose": np.eye(4).tolist()}
    (iphone / "pose_intrinsic_imu.json").write_text(json.dumps(meta))
    return out
