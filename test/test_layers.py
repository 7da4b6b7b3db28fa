"""
The package's layers hold: import-linter's contracts in .importlinter, kept by the tree as it is.

Layers, top to bottom: cli > ros > bag > viz > twin > fe > model (nothing imports upward), and
model, fe and twin import no rclpy, rerun or mcap (model no gmsh). The contracts are also run
on a copy of the package with one bad import injected, to show that each one can fail.
"""

import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).parent / 'lint-imports'


def _lint(cwd, pythonpath=None):
    """Run lint-imports in cwd (config: cwd/.importlinter); return (exit code, output)."""
    if not LINT.is_file():
        pytest.fail(f'{LINT} is missing: import-linter is a pinned dependency (requirements.txt);'
                    ' run `make setup`')
    env = dict(os.environ)
    if pythonpath:
        env['PYTHONPATH'] = str(pythonpath) + os.pathsep + env.get('PYTHONPATH', '')
    proc = subprocess.run([str(LINT), '--no-cache', '--no-logo', '.importlinter'], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=120)
    return proc.returncode, proc.stdout + proc.stderr


def test_the_tree_keeps_every_contract():
    code, out = _lint(ROOT)
    assert code == 0, out
    assert 'Contracts: 3 kept, 0 broken.' in out, out


def _copy(tmp_path):
    """Copy the package (sources only) and the contracts to tmp_path, importable from there."""
    shutil.copytree(ROOT / 'gear_twin', tmp_path / 'gear_twin',
                    ignore=shutil.ignore_patterns('__pycache__', '*.nbi', '*.nbc'))
    shutil.copy(ROOT / '.importlinter', tmp_path / '.importlinter')
    return tmp_path


@pytest.mark.parametrize('module, line, contract, edge', [
    (None, None, None, None),
    ('model/params.py', 'import rclpy', 'model, fe and twin import no ROS, rerun or mcap',
     'gear_twin.model.params -> rclpy'),
    ('twin/windows.py', 'import rerun', 'model, fe and twin import no ROS, rerun or mcap',
     'gear_twin.twin.windows -> rerun'),
    ('model/stress.py', 'from gear_twin.viz import plot', 'gear_twin layers',
     'gear_twin.model.stress -> gear_twin.viz.plot'),
    ('model/geometry.py', 'import gmsh', 'model imports no gmsh',
     'gear_twin.model.geometry -> gmsh'),
])
def test_a_bad_import_breaks_its_contract(tmp_path, module, line, contract, edge):
    copy = _copy(tmp_path)
    if module:
        path = copy / 'gear_twin' / module
        path.write_text(path.read_text() + f'\n\ndef _injected():\n    {line}  # noqa\n')
    code, out = _lint(copy, pythonpath=copy)
    if module is None:       # the copy itself is clean: what breaks below is the injection
        assert code == 0, out
        return
    assert code != 0, out
    assert f'{contract}' in out and 'BROKEN' in out, out
    assert edge in out, out
    assert 'Contracts: 2 kept, 1 broken.' in out, out
