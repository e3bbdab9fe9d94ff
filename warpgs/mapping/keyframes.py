"""The frames mapping optimises over, and the choice of one per iteration.

The active window (paper §3.3) holds the newest `window` frames on the device. Frames that leave it join a
pool of `past` earlier frames, kept in host memory with 8-bit colour (7 bytes a pixel: 5.7 MB a 1200x680
frame; page-locked on a GPU, so the copy of one into the iteration's target buffers runs asynchronously): a
share of the iterations goes to them (fitting every parameter but the positions, see Mapper._iteration). With
the window alone, the map refits what a surface looks like to the window's views only, and where appearance depends on
the view (glass, gloss, a sheer curtain against a window) it forgets how it looked from before: on
livingroom1 (every 3rd frame) the map rendered frame 0 at 36.4 dB four frames after it, at 23.9 dB twelve
frames after it. A frame joins the pool only where the camera moved `min_move` metres or turned `min_turn`
degrees since the last frame that joined, so the pool spans a stretch of the scan, not the last second of a
30 Hz stream; the oldest frame leaves once the pool is full, so memory stays bounded on any scan.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..errors import DataError
from ..io.checkpoint import nest, section
from ..kernels import keyframes as keyframes_kernels
from ..sources.frame import Frame

__all__ = ["FrameRing", "Keyframes"]


class FrameRing:
    """`size` frames (colour, depth, camera) in preallocated arrays on one device; the oldest is overwritten.
    Colour: N vec3 in [0, 1], or with `packed` Nx3 uint8 (kernels/keyframes.py converts)."""

    def __init__(self, size: int, width: int, height: int, device, *, packed: bool = False, pinned: bool = False):
        self.pixels = n = width * height
        self._rgb_dtype = np.uint8 if packed else np.float32
        self.rgb = [wp.zeros((n, 3), dtype=wp.uint8, device=device, pinned=pinned) if packed
                    else wp.zeros(n, dtype=wp.vec3, device=device, pinned=pinned) for _ in range(size)]
        self.depth = [wp.zeros(n, dtype=float, device=device, pinned=pinned) for _ in range(size)]
        self.depth2d = [d.reshape((height, width)) for d in self.depth]
        self.cameras: list[tuple[np.ndarray, np.ndarray] | None] = [None] * size
        self.next = 0

    def __len__(self) -> int:
        return len(self.rgb)

    def push(self, rgb, depth, K: np.ndarray, T_wc: np.ndarray) -> int:
        """Store a frame (NumPy images or arrays of this ring's layout); returns its slot."""
        slot = self.next
        for dest, src in ((self.rgb[slot], rgb), (self.depth[slot], depth)):
            if isinstance(src, wp.array):
                wp.copy(dest, src)
            else:
                dest.assign(src)
        self.cameras[slot] = (K, T_wc)
        self.next = (slot + 1) % len(self)
        return slot

    def filled(self) -> list[int]:
        return [i for i, c in enumerate(self.cameras) if c is not None]

    def newest(self) -> int:
        return (self.next - 1) % len(self)

    def state_dict(self) -> dict[str, np.ndarray]:
        out = {"next": np.array(self.next), "filled": np.array([c is not None for c in self.cameras], bool),
               "rgb": np.zeros((len(self), self.pixels, 3), self._rgb_dtype),
               "depth": np.zeros((len(self), self.pixels), np.float32),
               "K": np.zeros((len(self), 3, 3)), "T": np.zeros((len(self), 4, 4))}
        for slot, camera in enumerate(self.cameras):
            out["rgb"][slot], out["depth"][slot] = self.rgb[slot].numpy(), self.depth[slot].numpy()
            if camera is not None:
                out["K"][slot], out["T"][slot] = camera
        return out

    def load_state_dict(self, d: dict[str, np.ndarray], what: str) -> None:
        if len(d["filled"]) != len(self):
            raise DataError(f"checkpoint has {what} of {len(d['filled'])} frames, the config asks for {len(self)}")
        self.next = int(d["next"])
        for slot, filled in enumerate(d["filled"]):
            self.rgb[slot].assign(d["rgb"][slot])
            self.depth[slot].assign(d["depth"][slot])
            self.cameras[slot] = (d["K"][slot].copy(), d["T"][slot].copy()) if filled else None


def _moved(a: np.ndarray, b: np.ndarray, min_move: float, min_turn_deg: float) -> bool:
    """Whether camera-to-world poses a and b lie min_move metres or min_turn_deg degrees apart."""
    if np.linalg.norm(a[:3, 3] - b[:3, 3]) >= min_move:
        return True
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= min_turn_deg


class Keyframes:
    """The window (device) and the pool of past frames (host), and which frame each iteration fits."""

    def __init__(self, window: int, past: int, width: int, height: int, device, *, past_share: float,
                 min_move: float, min_turn: float):
        self.device = device = wp.get_device(device)
        self.window = FrameRing(window, width, height, device)
        self.past = FrameRing(past, width, height, "cpu", packed=True, pinned=device.is_cuda)
        self._packed = wp.zeros((width * height, 3), dtype=wp.uint8, device=device)  # colour on its way
        self.past_share = past_share if past > 0 else 0.0
        self.min_move, self.min_turn = min_move, min_turn

    def push(self, frame: Frame) -> int:
        """Add the newest frame to the window; the one it replaces may join the past frames. Returns its slot."""
        leaving = self.window.cameras[self.window.next]
        if leaving is not None and len(self.past):
            last = self.past.cameras[self.past.newest()]
            if last is None or _moved(leaving[1], last[1], self.min_move, self.min_turn):
                slot = self.window.next
                wp.launch(keyframes_kernels.pack_rgb8, dim=self.window.pixels, device=self.device,
                          inputs=[self.window.rgb[slot]], outputs=[self._packed])
                self.past.push(self._packed, self.window.depth[slot], *leaving)
        rgb = np.ascontiguousarray(frame.rgb, np.float32).reshape(-1, 3)
        depth = np.ascontiguousarray(frame.depth, np.float32).reshape(-1)
        return self.window.push(rgb, depth, frame.K, frame.T_wc)

    def choose(self, count: int, rng: np.random.Generator, near: tuple[np.ndarray, float] | None = None
               ) -> list[tuple[FrameRing, int]]:
        """`count` (ring, slot) picks: a past frame with probability past_share (while there are any), else a
        window frame, each uniformly. near (centre, radius): only past frames whose camera lies within the
        radius of the centre (metres) count."""
        window, past = self.window.filled(), self.past.filled()
        if near is not None:
            centre, radius = near
            past = [s for s in past if np.linalg.norm(self.past.cameras[s][1][:3, 3] - centre) <= radius]
        share = self.past_share if past else 0.0
        return [(self.past, past[rng.integers(len(past))]) if rng.random() < share
                else (self.window, window[rng.integers(len(window))]) for _ in range(count)]

    def load(self, ring: FrameRing, slot: int, rgb: wp.array, depth: wp.array) -> tuple[np.ndarray, np.ndarray]:
        """Copy a chosen frame's images into `rgb` (N vec3) and `depth` (N) on the device; returns its (K, T_wc)."""
        wp.copy(depth, ring.depth[slot])
        if ring is self.past:
            wp.copy(self._packed, ring.rgb[slot])
            wp.launch(keyframes_kernels.unpack_rgb8, dim=ring.pixels, device=self.device, inputs=[self._packed],
                      outputs=[rgb])
        else:
            wp.copy(rgb, ring.rgb[slot])
        return ring.cameras[slot]

    def state_dict(self) -> dict[str, np.ndarray]:
        wp.synchronize()  # copies into the past frames' page-locked memory run asynchronously
        return {**nest("window", self.window.state_dict()), **nest("past", self.past.state_dict())}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.window.load_state_dict(section(d, "window"), "a window")
        self.past.load_state_dict(section(d, "past"), "a past-frame pool")
