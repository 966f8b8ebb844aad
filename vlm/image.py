"""Image preprocessing: RGB file -> resized, ImageNet-normalised tensor, as one tile or as InternVL's dynamic tiles.

`dynamic_preprocess` is InternVL's tiling (internvl_chat/internvl/train/dataset.py): the image is cut into the grid
of at most `max_num` 448 px tiles whose aspect ratio is closest to its own, plus a thumbnail of the whole. With
`max_num = 1` it is one tile, the image resized to the ViT's input, which is what the micro models and the CPU demo
use."""

from __future__ import annotations

import os

import numpy as np
import torch
from PIL import Image

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


MAX_TILES = 40  # the most tiles an image budget may name (model.max_tiles, generate --max-tiles)

def resized_rgb(img: Image.Image, size: int) -> torch.Tensor:
    """PIL image -> [3, size, size] uint8 RGB, resized with BICUBIC: what `to_tensor` normalises, in a quarter of
    its bytes (so a cache of many images keeps these)."""
    img = img.convert("RGB")
    if img.size != (size, size):
        img = img.resize((size, size), Image.BICUBIC)
    return torch.from_numpy(np.array(img, dtype=np.uint8)).permute(2, 0, 1)


def normalise(rgb: torch.Tensor) -> torch.Tensor:
    """[..., 3, H, W] uint8 RGB -> float32, ImageNet-normalised."""
    x = rgb.to(torch.float32) / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std


def to_tensor(img: Image.Image, size: int) -> torch.Tensor:
    """PIL image -> [3, size, size] float32, resized with BICUBIC and normalised."""
    return normalise(resized_rgb(img, size))


def load_rgb(path: str | os.PathLike, size: int) -> torch.Tensor:
    """Read an image file -> [3, size, size] uint8 RGB at `size` (`normalise` makes it the model's input)."""
    return load_tiles(path, size)[0]


def load_image(path: str | os.PathLike, size: int) -> torch.Tensor:
    """Read an image file -> [3, size, size] normalised tensor."""
    return normalise(load_rgb(path, size))


def tile_grid(width: int, height: int, max_num: int, image_size: int, min_num: int = 1) -> tuple[int, int]:
    """InternVL's `find_closest_aspect_ratio`: the (cols, rows) grid with min_num <= cols*rows <= max_num whose
    aspect ratio is closest to width / height. Grids are tried in order of tile count; on a tie the later one wins
    if the image's area exceeds half the grid's (so a large image gets more tiles of the same shape)."""
    if max_num < 1 or not 1 <= min_num <= max_num:
        raise ValueError(f"tiles: need 1 <= min_num <= max_num, got min_num {min_num}, max_num {max_num}")
    aspect = width / height
    grids = sorted(
        {(i, j) for n in range(min_num, max_num + 1) for i in range(1, n + 1) for j in range(1, n + 1)
         if min_num <= i * j <= max_num},
        key=lambda g: g[0] * g[1],
    )
    best, best_diff = (1, 1), float("inf")
    for g in grids:
        diff = abs(aspect - g[0] / g[1])
        if diff < best_diff:
            best, best_diff = g, diff
        elif diff == best_diff and width * height > 0.5 * image_size * image_size * g[0] * g[1]:
            best = g
    return best


def tile_budget(max_tiles: int, n_images: int) -> int:
    """The tiles each of a prompt's `n_images` images may use when they share `max_tiles` (before the thumbnail):
    InternVL's fine-tune rule, max(1, max_dynamic_patch // num_image)."""
    return max(1, max_tiles // max(n_images, 1))


def tile_count(width: int, height: int, max_num: int, image_size: int, use_thumbnail: bool = True) -> int:
    """How many tiles `dynamic_preprocess` gives an image of this size (each becomes the ViT's input once)."""
    cols, rows = tile_grid(width, height, max_num, image_size)
    n = cols * rows
    return n + 1 if use_thumbnail and n > 1 else n


def dynamic_preprocess(
    img: Image.Image, min_num: int = 1, max_num: int = 12, image_size: int = 448, use_thumbnail: bool = True
) -> list[Image.Image]:
    """InternVL dynamic tiling: resize the image to its `tile_grid`, crop the tiles row-major, and add a thumbnail
    (the whole image at `image_size`) when there is more than one tile."""
    cols, rows = tile_grid(*img.size, max_num, image_size, min_num)
    resized = img.resize((image_size * cols, image_size * rows), Image.BICUBIC)
    tiles = []
    for k in range(cols * rows):
        x0, y0 = (k % cols) * image_size, (k // cols) * image_size
        tiles.append(resized.crop((x0, y0, x0 + image_size, y0 + image_size)))
    if use_thumbnail and len(tiles) > 1:
        tiles.append(img.resize((image_size, image_size), Image.BICUBIC))
    return tiles


def tiles_rgb(img: Image.Image, size: int, max_num: int = 1, use_thumbnail: bool = True) -> torch.Tensor:
    """PIL image -> [n_tiles, 3, size, size] uint8 RGB: `dynamic_preprocess`'s tiles, in its order (one tile, the
    image resized as `resized_rgb` does it, when max_num is 1)."""
    img = img.convert("RGB")
    if max_num == 1:
        return resized_rgb(img, size)[None]
    return torch.stack([resized_rgb(t, size) for t in dynamic_preprocess(img, 1, max_num, size, use_thumbnail)])


def _open(path: str | os.PathLike):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such image file")
    try:
        return Image.open(path)
    except (OSError, SyntaxError) as e:  # Pillow raises these on corrupt or unknown formats
        raise ValueError(f"{path}: cannot read image ({e})") from None


def image_dims(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from the file's header, without decoding the pixels."""
    with _open(path) as img:
        return img.size


def load_tiles(path: str | os.PathLike, size: int, max_num: int = 1, use_thumbnail: bool = True) -> torch.Tensor:
    """Read an image file -> [n_tiles, 3, size, size] uint8 RGB (`tiles_rgb`)."""
    with _open(path) as img:
        try:
            return tiles_rgb(img, size, max_num, use_thumbnail)
        except (OSError, SyntaxError) as e:  # a truncated file fails when its pixels are decoded
            raise ValueError(f"{path}: cannot read image ({e})") from None
