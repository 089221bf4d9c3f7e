"""Compact (float16 + per-channel int8) model state: round trip, error bound, loading."""

import pytest
import torch

from cmr_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from cmr_cli.errors import CmrError
from cmr_cli.compact import INT8_SUFFIX, SCALE_SUFFIX, compact_state_dict, expand_state_dict, is_compact


def _state():
    g = torch.Generator().manual_seed(0)
    return {"big.weight": torch.randn(8, 4, 3, 3, generator=g) * torch.arange(1, 9).float()[:, None, None, None],
            "small.bias": torch.randn(8, generator=g),
            "bn.num_batches_tracked": torch.tensor(7)}


def test_int8_error_is_within_half_a_step_per_channel():
    s = _state()
    c = compact_state_dict(s, int8_min_numel=100)
    assert c["big.weight" + INT8_SUFFIX].dtype == torch.int8
    assert c["big.weight" + SCALE_SUFFIX].shape == (8,)
    assert c["small.bias"].dtype == torch.float16
    assert c["bn.num_batches_tracked"].dtype == torch.int64 and int(c["bn.num_batches_tracked"]) == 7
    assert is_compact(c) and not is_compact(s)
    e = expand_state_dict(c)
    assert set(e) == set(s) and all(e[k].dtype == s[k].dtype for k in s)
    step = s["big.weight"].abs().flatten(1).amax(1) / 127
    err = (e["big.weight"] - s["big.weight"]).abs().flatten(1).amax(1)
    assert torch.all(err <= step * 0.5 + 1e-7)
    # each channel's largest weight is exact up to float rounding
    assert torch.allclose(e["big.weight"].abs().flatten(1).amax(1), s["big.weight"].abs().flatten(1).amax(1))
    assert torch.allclose(e["small.bias"], s["small.bias"], atol=1e-3)


def test_plain_state_unchanged_and_inconsistent_state_refused():
    s = _state()
    assert all(torch.equal(expand_state_dict(s)[k], s[k]) for k in s)
    c = compact_state_dict(s, int8_min_numel=100)
    with pytest.raises(ValueError, match="scale"):
        expand_state_dict({k: v for k, v in c.items() if not k.endswith(SCALE_SUFFIX)})
    with pytest.raises(ValueError, match="8-bit"):
        expand_state_dict({k: v for k, v in c.items() if not k.endswith(INT8_SUFFIX)})


def test_load_checkpoint_widens_a_compact_model(tmp_path):
    s = _state()
    p = tmp_path / "m.pt"
    save_checkpoint(p, Checkpoint(model_config={}, mesh={}, category={}, options={},
                                  model=compact_state_dict(s, int8_min_numel=100)))
    ck = load_checkpoint(p)
    assert set(ck.model) == set(s) and ck.model["big.weight"].dtype == torch.float32
    bad = {k: v for k, v in compact_state_dict(s, int8_min_numel=100).items() if not k.endswith(SCALE_SUFFIX)}
    save_checkpoint(p, Checkpoint(model_config={}, mesh={}, category={}, options={}, model=bad))
    with pytest.raises(CmrError, match="inconsistent"):
        load_checkpoint(p)
