"""The backport of LeRobot 0.7's column-pruned delta queries (lerobot_caat.datasets.delta_queries).

On a real image-dtype LeRobotDataset with an action chunk: the same samples as LeRobot 0.6.1's own query,
bit for bit (an episode-filtered dataset included, padding at episode ends included), with one PNG decode per
image key per sample instead of one per key per chunk row; installed by importing the plugin, and left out
where LeRobot has the fix or the switch says so.
"""

from __future__ import annotations

import pytest
import torch
from datasets.features import image as hf_image
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

import lerobot_caat  # noqa: F401  (installs the backport)
from lerobot_caat.datasets import delta_queries

CHUNK = 5


def _dataset(tactile_dataset, episodes: list[int] | None = None) -> LeRobotDataset:
    repo_id, root = tactile_dataset
    fps = LeRobotDatasetMetadata(repo_id, root=root).fps
    return LeRobotDataset(
        repo_id, root=root, episodes=episodes, delta_timestamps={"action": [i / fps for i in range(CHUNK)]}
    )


@pytest.fixture
def upstream_query(monkeypatch):
    """Switches a test to LeRobot 0.6.1's own delta query (the one the backport replaces)."""

    def use_upstream() -> None:
        monkeypatch.setattr(DatasetReader, "_query_hf_dataset", delta_queries.query_hf_dataset.__wrapped__)

    return use_upstream


def _items(ds: LeRobotDataset) -> list[dict]:
    return [ds[i] for i in range(len(ds))]


def _assert_same(got: list[dict], expected: list[dict]) -> None:
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert list(a) == list(b)
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key


def test_the_backport_is_installed_by_importing_the_plugin():
    assert DatasetReader._query_hf_dataset is delta_queries.query_hf_dataset
    assert delta_queries.install() is True  # idempotent


@pytest.mark.parametrize("episodes", [None, [2, 0]], ids=["all episodes", "episode-filtered"])
def test_samples_are_those_of_lerobots_own_query(tactile_dataset, upstream_query, episodes):
    backported = _items(_dataset(tactile_dataset, episodes))
    assert any(item["action_is_pad"].any() for item in backported)  # episode ends are covered
    upstream_query()
    _assert_same(backported, _items(_dataset(tactile_dataset, episodes)))


def test_a_sample_decodes_each_image_once_not_once_per_chunk_row(
    tactile_dataset, upstream_query, monkeypatch
):
    decodes = []
    decode_example = hf_image.Image.decode_example

    def counting(self, value, token_per_repo_id=None):
        decodes.append(1)
        return decode_example(self, value, token_per_repo_id=token_per_repo_id)

    monkeypatch.setattr(hf_image.Image, "decode_example", counting)
    ds = _dataset(tactile_dataset)
    n_images = len(ds.meta.camera_keys)
    assert n_images == 3  # the camera and two tactile images

    def decodes_per_sample() -> float:
        decodes.clear()
        for i in range(len(ds)):
            ds[i]
        return len(decodes) / len(ds)

    assert decodes_per_sample() == n_images
    upstream_query()
    assert decodes_per_sample() == n_images * (1 + CHUNK)


def test_column_views_follow_a_reloaded_dataset(tactile_dataset):
    ds = _dataset(tactile_dataset)
    reader = ds.reader
    first = delta_queries._column_view(reader, "action")
    assert delta_queries._column_view(reader, "action") is first
    reader.hf_dataset = reader.hf_dataset.select(range(len(reader.hf_dataset)))  # a reload: a new object
    second = delta_queries._column_view(reader, "action")
    assert second is not first and len(second) == len(first)


def test_install_leaves_lerobot_alone_where_it_has_the_fix_or_is_told_to(monkeypatch):
    upstream = delta_queries.query_hf_dataset.__wrapped__
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", upstream)
    monkeypatch.setenv(delta_queries.BACKPORT_ENV, "0")
    assert delta_queries.install() is False
    assert DatasetReader._query_hf_dataset is upstream
    monkeypatch.delenv(delta_queries.BACKPORT_ENV)
    monkeypatch.setattr(
        DatasetReader, "_column_view", lambda self, key: None, raising=False
    )  # LeRobot >= 0.7
    assert delta_queries.install() is False
    assert DatasetReader._query_hf_dataset is upstream
