"""bench/node_models.py: its variants are the gear sets they name; bad ones say how to fix."""

import importlib.util
from pathlib import Path

from gear_twin.model.params import config_hash, load_gearset
from gear_twin.model.resources import default_gearset_path
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location('bench_node_models',
                                                  ROOT / 'bench' / 'node_models.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize('model', ['ltca', 'square_wave', 'constant'])
def test_gearset_with_model_is_the_default_with_only_that_model(tmp_path, model):
    """The bench's gear set = the paper gear set with only stiffness_model set (config hash)."""
    bench = _bench()
    path = bench.gearset_with_model(str(ROOT), model, str(tmp_path))
    got = load_gearset(path)
    want = load_gearset(default_gearset_path()).with_model(stiffness_model=model)
    assert got.model.stiffness_model == model
    assert config_hash(got) == config_hash(want)
    assert got == want


def test_gearset_with_model_empty_is_the_file_itself(tmp_path):
    bench = _bench()
    assert bench.gearset_with_model(str(ROOT), '', str(tmp_path)) == str(
        ROOT / 'config' / 'paper_gearset.yaml')


def test_parse_variant_and_node_module(tmp_path):
    bench = _bench()
    label, tree, model = bench.parse_variant(f'here={ROOT}:square_wave')
    assert (label, tree, model) == ('here', str(ROOT.resolve()), 'square_wave')
    assert bench.parse_variant(f'own={ROOT}')[2] == ''
    assert bench.node_module(tree) == 'gear_twin.cli.node'
    old = tmp_path / 'old'
    (old / 'gear_twin').mkdir(parents=True)
    (old / 'gear_twin' / 'node.py').write_text('')
    assert bench.node_module(str(old)) == 'gear_twin.node'   # the layout before 2026-12-17
    with pytest.raises(ValueError, match=r'LABEL=PATH\[:MODEL\]'):
        bench.parse_variant(str(ROOT))
    with pytest.raises(ValueError, match='is not a directory'):
        bench.parse_variant(f'x={tmp_path / "missing"}:ltca')
    with pytest.raises(ValueError, match='neither gear_twin/cli/node.py nor gear_twin/node.py'):
        bench.node_module(str(tmp_path))
