"""Reading the next batch's images while a step computes: the SFT and GRPO loops ask the policy to prefetch exactly
the prompts their next step prepares (none after the last step); the store's background reads give the same input
as reading in the step, keep its byte budget, and raise a broken file's error where the step reads it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from data.schema import PlanningSample
from drive_r1.recipes.common import DrivePrompt, ImageStore
from grpo_core.config import GRPOConfig, SFTConfig
from grpo_core.dist import DistEnv
from grpo_core.grpo import grpo_train
from grpo_core.sft import sft_train
from grpo_core.toy import ToyPolicy


class RecordingToy(ToyPolicy):
    """The toy policy, recording which prompts each prepare and each prefetch call is given."""

    def __init__(self) -> None:
        super().__init__()
        self.prepared: list[list[int]] = []
        self.prefetched: list[list[int]] = []

    def prepare(self, prompts):
        self.prepared.append([id(p) for p in prompts])
        return super().prepare(prompts)

    def prefetch(self, prompts):
        self.prefetched.append([id(p) for p in prompts])


def test_sft_prefetches_the_next_steps_batch():
    torch.manual_seed(0)
    examples = [([1, 3 + i, 4 + i], [5 + i, 2]) for i in range(10)]  # 10 examples, batch 4: epochs wrap mid-batch
    policy = RecordingToy()
    sft_train(policy, examples, SFTConfig(steps=5, batch_size=4, micro_batch_size=4, lr=1e-3, progress=False,
                                          device="cpu"), env=DistEnv())
    assert len(policy.prepared) == 5 and policy.prefetched == policy.prepared[1:]


def test_grpo_prefetches_the_next_steps_prompts():
    torch.manual_seed(0)
    prompts = [[1, i, 30 - i] for i in range(3, 10)]

    def reward(ps, comp, g):
        return (comp.ids % 2 == 0).float().mean(1), {}

    policy = RecordingToy()
    grpo_train(policy, prompts, reward, GRPOConfig(steps=4, prompts_per_step=3, group_size=2, max_new_tokens=4,
                                                   lr=1e-3, progress=False, device="cpu"), env=DistEnv())
    assert len(policy.prepared) == 4 and policy.prefetched == policy.prepared[1:]


def images(root, n, size=(96, 54)):
    rng = np.random.default_rng(1)
    for k in range(n):
        Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).save(root / f"{k}.png")


def sample(root, *ks):
    return PlanningSample(id="s", scene="s", images=[{"camera": f"C{k}", "path": f"{k}.png"} for k in ks],
                          ego_history=[], ego_status={}, command="FORWARD", future=[], future_mask=[],
                          meta_action={}, root=str(root))


@pytest.mark.parametrize("max_tiles", [1, 4])
def test_prefetched_images_equal_the_ones_read_in_the_step(tmp_path, max_tiles):
    images(tmp_path, 6)
    plain = ImageStore(28, max_tiles=max_tiles)
    one = 3 * 28 * 28 * (1 if max_tiles == 1 else 3)  # bytes of one cached image: 1 tile, or 2x1 + thumbnail
    ahead = ImageStore(28, max_bytes=3 * one, max_tiles=max_tiles)
    batches = [(0, 1), (2, 3), (4, 5), (0, 5), (1,)]
    for now, nxt in zip(batches, [*batches[1:], None]):
        got = DrivePrompt([], None, sample(tmp_path, *now), ahead).pixels()
        if nxt is not None:
            DrivePrompt([], None, sample(tmp_path, *nxt), ahead).prefetch()
        assert torch.equal(got, plain.pixels(sample(tmp_path, *now)))
    ahead._loader.shutdown(wait=True)
    assert ahead.bytes <= 3 * one and ahead.bytes == sum(t.numel() for t in ahead._cache.values())
    assert (tmp_path / "1.png", 4 if max_tiles == 4 else 1) in ahead._cache and not ahead._pending
    # blank and drop prompts read no file, and prompts that hold their pixels have nothing to load
    blank = ImageStore(28)
    DrivePrompt([], None, sample(tmp_path, 2), blank, "blank").prefetch()
    DrivePrompt([], torch.zeros(1, 3, 28, 28), sample(tmp_path, 2), blank).prefetch()
    assert blank._loader is None


def test_a_broken_file_prefetched_raises_its_error_when_the_step_reads_it(tmp_path):
    images(tmp_path, 1)
    (tmp_path / "1.png").write_bytes(b"\x89PNG but not really")
    store = ImageStore(28)
    store.prefetch(sample(tmp_path, 0, 1))
    with pytest.raises(ValueError, match=r"1\.png: cannot read image"):
        store.pixels(sample(tmp_path, 0, 1))
    store._loader.shutdown(wait=True)
    assert not store._pending and list(store._cache) == [(tmp_path / "0.png", 1)]


def test_a_prefetched_image_is_read_once(tmp_path, monkeypatch):
    import drive_r1.recipes.common as common

    images(tmp_path, 3)
    reads = []
    real = common.load_tiles
    monkeypatch.setattr(common, "load_tiles", lambda path, *a: reads.append(path) or real(path, *a))
    store = ImageStore(28)
    store.prefetch(sample(tmp_path, 0, 1))
    store.prefetch(sample(tmp_path, 0, 1))  # already on its way: not queued again
    x = store.pixels(sample(tmp_path, 0, 1))  # waits for the loader where it has not finished
    store._loader.shutdown(wait=True)
    assert sorted(reads) == [tmp_path / "0.png", tmp_path / "1.png"]
    assert torch.equal(x, ImageStore(28).pixels(sample(tmp_path, 0, 1)))
