"""Policy training data: :class:`DemoFrames`, every frame of a LeRobot v3.0 demonstration dataset
as the policies' batch contract (POLICY.md §5.3), and :class:`TokenCache`, the frozen geometry
transformer's tokens of every frame, computed once (``--cache-tokens``).

Images are decoded once, at construction, and held as uint8 (F, H, W, 3) per camera at the size
the policy reads. Measured on the 2-core CPU machine at 128×96: decoding both PNGs of a frame
costs 1.6 ms, so decoding per item would add ≈ 13 ms to every batch of 8, more than a tiny SST
step on cached tokens; holding them costs H·W·6 bytes a frame (74 KB at 128×96, 0.9 MB at
512×288, i.e. 0.9 GB per 1000 frames at the paper's size).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..dataset.lerobot import STATS_PATH, LeRobotReader
from ..errors import DatasetError

LEFT = "observation.images.left"
RIGHT = "observation.images.right"
STATE = "observation.state"
ACTION = "action"
IS_PAD = "action_is_pad"
INDEX = "index"
IMAGE_KEYS = (LEFT, RIGHT)

#: Per-view token levels of a batch, as ``SSTPolicy.backbone_tokens`` returns them.
Tokens = tuple[list[Tensor], list[Tensor]]


def _resize(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(T, h, w, 3) uint8 → (T, H, W, 3) with cv2 INTER_AREA (unchanged when already (H, W))."""
    import cv2

    h, w = size
    if images.shape[1:3] == (h, w):
        return images
    out = np.empty((len(images), h, w, 3), np.uint8)
    for i, img in enumerate(images):
        out[i] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return out


class DemoFrames(torch.utils.data.Dataset):
    """Every frame of the LeRobot dataset at ``root``, one item per frame (global index order).

    An item: ``observation.images.left`` / ``.right`` (3, H, W) float32 in [0, 1] (resized with
    cv2 INTER_AREA to ``image_size`` (H, W) when given and different), ``observation.state`` (S,)
    float32, ``action`` (k, A) float32 = the actions of frames t … t+k-1 with ``k = chunk_size``,
    ``action_is_pad`` (k,) bool, True past the episode end, where the action repeats the
    episode's last one (LeRobot's ``delta_timestamps`` padding), and ``index`` (the global frame
    index, int64). :meth:`batch` builds a stacked batch of many items at once.
    """

    def __init__(self, root: str | Path, chunk_size: int, image_size: tuple[int, int] | None = None):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.root = Path(root)
        self.chunk_size = int(chunk_size)
        reader = LeRobotReader(self.root)
        for key in (*IMAGE_KEYS, STATE, ACTION):
            if key not in reader.features:
                raise DatasetError(self.root / "meta/info.json", f"has no feature {key!r} (a demos dataset needs it)")
        if reader.num_frames == 0:
            raise DatasetError(self.root / "meta/info.json", "holds no frames")
        self.state_dim = int(np.prod(reader.features[STATE]["shape"]))
        self.action_dim = int(np.prod(reader.features[ACTION]["shape"]))
        size = reader.features[LEFT]["shape"] if image_size is None else image_size
        self.image_size: tuple[int, int] = (int(size[0]), int(size[1]))
        images: dict[str, list[np.ndarray]] = {key: [] for key in IMAGE_KEYS}
        states, actions, stops = [], [], []
        for i, ep in enumerate(reader.episodes):
            rows = reader.episode(i)
            for key in IMAGE_KEYS:
                images[key].append(_resize(rows[key], self.image_size))
            states.append(rows[STATE].reshape(len(rows[STATE]), -1).astype(np.float32))
            actions.append(rows[ACTION].reshape(len(rows[ACTION]), -1).astype(np.float32))
            stops.append(np.full(len(rows[ACTION]), int(ep["dataset_to_index"]), np.int64))
        self.images = {key: np.concatenate(v) for key, v in images.items()}
        self.states = np.concatenate(states)
        self.actions = np.concatenate(actions)
        #: Per frame: the global index one past its episode's last frame.
        self.episode_stop = np.concatenate(stops)
        self.num_episodes = len(reader.episodes)

    def __len__(self) -> int:
        return len(self.states)

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """``meta/stats.json`` as ``{feature: {stat: np.ndarray}}``."""
        path = self.root / STATS_PATH
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise DatasetError(path, f"unreadable stats ({type(err).__name__})") from err
        missing = [k for k in (STATE, ACTION) if not isinstance(doc.get(k), dict) or not {"mean", "std"} <= set(doc[k])]
        if missing:
            raise DatasetError(path, f"holds no mean/std of {', '.join(missing)}")
        return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in doc.items() if isinstance(d, dict)}

    def chunk(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, k, A) and is_pad (B, k) of the chunks starting at the frames ``indices``."""
        wanted = indices[:, None] + np.arange(self.chunk_size)[None]
        stop = self.episode_stop[indices][:, None]
        is_pad = wanted >= stop
        return self.actions[np.minimum(wanted, stop - 1)], is_pad

    def batch(self, indices: Sequence[int] | np.ndarray | Tensor, images: bool = True) -> dict[str, Tensor]:
        """The stacked items of ``indices`` (each key with a leading batch dimension B);
        ``images=False`` leaves the images out (training on cached tokens)."""
        idx = np.asarray(indices.cpu() if isinstance(indices, Tensor) else indices, dtype=np.int64).reshape(-1)
        if idx.size and not (0 <= idx.min() and idx.max() < len(self)):
            raise IndexError(f"frame indices must lie in 0..{len(self) - 1}, got {idx.min()}..{idx.max()}")
        action, is_pad = self.chunk(idx)
        out = {
            STATE: torch.from_numpy(self.states[idx]),
            ACTION: torch.from_numpy(action),
            IS_PAD: torch.from_numpy(is_pad),
            INDEX: torch.from_numpy(idx),
        }
        if images:
            for key in IMAGE_KEYS:
                out[key] = torch.from_numpy(self.images[key][idx]).permute(0, 3, 1, 2).float().div_(255.0)
        return out

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range 0..{len(self) - 1}")
        return {k: v[0] for k, v in self.batch([i % len(self)]).items()}


class TokenCache:
    """``policy.backbone_tokens(left, right)`` of every frame of ``frames``, computed once (in
    batches of ``batch_size``, without gradients, under ``autocast`` when given) and held on the
    policy's device as float32 (F, N, C_l) per view and level. :meth:`get` gives back a batch's
    tokens by frame index: the ``tokens=`` argument of ``SSTPolicy.forward`` / ``predict_chunk``.

    Only valid for a frozen geometry transformer (its tokens never change while training).
    ``fingerprint`` identifies what the tokens depend on (the geometry weights, the images), so a
    file saved by :meth:`save` is reused by :meth:`load` only for the same inputs.
    """

    def __init__(self, left: list[Tensor], right: list[Tensor], fingerprint: str):
        self.left, self.right, self.fingerprint = left, right, fingerprint

    @classmethod
    def compute(
        cls, policy: Any, frames: DemoFrames, batch_size: int = 32, autocast: dict[str, Any] | None = None
    ) -> TokenCache:
        """The tokens of every frame of ``frames`` (the policy's ``config.image_size``)."""
        if not policy.config.freeze_geometry:
            raise ValueError("token caching needs a frozen geometry transformer (freeze_geometry = True)")
        if tuple(frames.image_size) != tuple(policy.config.image_size):
            raise ValueError(f"frames are {frames.image_size}, the policy reads {policy.config.image_size}")
        device = next(policy.parameters()).device
        levels: tuple[list[list[Tensor]], list[list[Tensor]]] = ([], [])
        was_training = policy.training
        policy.eval()
        try:
            with torch.no_grad(), torch.autocast(**(autocast or {"device_type": device.type, "enabled": False})):
                for start in range(0, len(frames), batch_size):
                    b = frames.batch(np.arange(start, min(start + batch_size, len(frames))))
                    left, right = policy.backbone_tokens(b[LEFT].to(device), b[RIGHT].to(device))
                    for view, toks in zip(levels, (left, right), strict=True):
                        view.append([t.float() for t in toks])
        finally:
            policy.train(was_training)
        merged = tuple([torch.cat([part[lvl] for part in view]) for lvl in range(len(view[0]))] for view in levels)
        return cls(merged[0], merged[1], fingerprint(policy, frames))

    def __len__(self) -> int:
        return len(self.left[0])

    def get(self, indices: Tensor | Sequence[int] | np.ndarray) -> Tokens:
        """The cached tokens of the frames ``indices``: (left levels, right levels), each (B, N, C_l)."""
        idx = torch.as_tensor(np.asarray(indices, dtype=np.int64), device=self.left[0].device)
        return [t[idx] for t in self.left], [t[idx] for t in self.right]

    def nbytes(self) -> int:
        """Bytes the tokens occupy."""
        return sum(t.numel() * t.element_size() for t in (*self.left, *self.right))

    def save(self, path: str | Path) -> Path:
        """Write the cache to ``path`` (a ``.pt`` file, atomically)."""
        import io

        from ..dataset.layout import atomic_write

        buf = io.BytesIO()
        state = {"left": [t.cpu() for t in self.left], "right": [t.cpu() for t in self.right]}
        torch.save({**state, "fingerprint": self.fingerprint}, buf)
        return atomic_write(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, fingerprint: str, device: torch.device | str = "cpu") -> TokenCache | None:
        """The cache saved at ``path`` when it exists, reads and has this ``fingerprint``; else None."""
        try:
            state = torch.load(path, map_location=device, weights_only=True)
        except Exception:  # missing, truncated or foreign: recompute
            return None
        if not isinstance(state, dict) or state.get("fingerprint") != fingerprint:
            return None
        return cls(list(state["left"]), list(state["right"]), fingerprint)


def estimated_cache_bytes(policy: Any, frames: int) -> int:
    """Bytes a float32 :class:`TokenCache` of ``frames`` frames would take for this SST policy."""
    geo = policy.geometry.config
    h, w = policy.grid
    per_view = h * w * (geo.enc_embed_dim + 3 * geo.dec_embed_dim)
    return int(frames) * 2 * per_view * 4


def fingerprint(policy: Any, frames: DemoFrames) -> str:
    """A digest of what the tokens depend on: the geometry weights, the image size and the pixels."""
    import hashlib

    digest = hashlib.sha256()
    for name, tensor in sorted(policy.geometry.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    digest.update(repr(tuple(frames.image_size)).encode())
    for key in IMAGE_KEYS:
        digest.update(np.ascontiguousarray(frames.images[key]).tobytes())
    return digest.hexdigest()


def gib(n: int) -> str:
    """``n`` bytes in GiB, for messages."""
    return f"{n / 2**30:.2f} GiB"
