"""ament pep257 docstring check, as ament_python packages run it."""

from ament_pep257.main import main
import pytest


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=['gear_twin', 'test', 'bench', 'setup.py'])
    assert rc == 0, 'Found code style errors / warnings'
