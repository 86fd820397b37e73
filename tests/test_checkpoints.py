"""A weights file's card: the saved one, extended by card.json beside it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from flownorm_vo.checkpoints import weights_card
from flownorm_vo.errors import InputError


def test_card_json_extends_the_saved_card(tmp_path: Path) -> None:
    path = tmp_path / "net.pt"
    torch.save({"model": {}, "network": {}, "card": {"sigma": 1.0, "date": "old"}}, path)
    assert weights_card(path) == {"sigma": 1.0, "date": "old"}
    (tmp_path / "card.json").write_text('{"date": "new", "iterations": 7}')
    assert weights_card(path) == {"sigma": 1.0, "date": "new", "iterations": 7}


def test_invalid_card_json_names_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "net.pt"
    torch.save({"model": {}, "card": {}}, path)
    (tmp_path / "card.json").write_text('{\n  "sigma": ,\n}')
    with pytest.raises(InputError) as err:
        weights_card(path)
    assert str(err.value).startswith(f"{tmp_path / 'card.json'}:2: invalid JSON")
