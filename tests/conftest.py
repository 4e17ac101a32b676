"""Shared fixtures (helpers live in caat_test_utils.py, importable because pytest adds tests/ to sys.path)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("WANDB_MODE", "disabled")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from caat_test_utils import write_tactile_dataset  # noqa: E402


@pytest.fixture(scope="session")
def tactile_dataset(tmp_path_factory) -> tuple[str, Path]:
    """(repo_id, root) of a tiny camera + two-tactile dataset shared by the session's tests."""
    root = tmp_path_factory.mktemp("data") / "caat_tiny"
    write_tactile_dataset(root)
    return "local/caat_tiny", root


@pytest.fixture(scope="session")
def tokenizer(tmp_path_factory) -> Path:
    """A tiny offline word-level tokenizer folder for caat_pi0 (the Hub's PaliGemma tokenizer is unreachable)."""
    from caat_pi0_test_utils import make_tiny_tokenizer

    return make_tiny_tokenizer(tmp_path_factory.mktemp("tok") / "tiny_tokenizer")
