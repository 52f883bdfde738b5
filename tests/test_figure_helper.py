"""The helper process that draws part of simulate's figures (``piezojax.plots.helper``): the
same files, byte for byte, as drawn in one process; a helper that fails leaves the figures to
the command; Ctrl-C's ``terminate_all`` ends it (issue "Interactive speed")."""

import pytest
from test_cli import SHORT, paper_variant, run

from piezojax.cli import simulate as cli_simulate
from piezojax.plots import helper
from piezojax.plots.simulation import SIMULATION_FIGURES


def _pngs(out):
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.png"))}


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """simulate's figures, every one drawn by the command's own process."""
    tmp = tmp_path_factory.mktemp("one")
    config = paper_variant(tmp, "short.toml", SHORT)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(helper.ENV, "0")
        rc, _, err = run("simulate", config, "--out", tmp / "out")
    assert rc == 0, err
    return config, _pngs(tmp / "out")


def test_the_helper_draws_its_share_and_the_same_bytes(one_process, tmp_path, monkeypatch):
    config, want = one_process
    assert sorted(want) == sorted(SIMULATION_FIGURES)
    drawn = []
    real = helper.Share.result

    def result(share):
        value = real(share)
        drawn.append(value)
        return value

    monkeypatch.setenv(helper.ENV, "1")
    monkeypatch.setattr(helper.Share, "result", result)
    rc, _, err = run("simulate", config, "--out", tmp_path / "out")
    assert rc == 0, err
    # the helper answered with its share (not None: the command did not draw it itself)
    assert [sorted(p.name for p in d) for d in drawn] == [sorted(cli_simulate.HELPER_SHARE)]
    assert _pngs(tmp_path / "out") == want


def test_a_helper_that_fails_leaves_its_figures_to_the_command(one_process, tmp_path,
                                                               monkeypatch):  # fmt: skip
    config, want = one_process
    monkeypatch.setenv(helper.ENV, "1")
    monkeypatch.setattr(helper, "_BOOT", "import sys; sys.exit(3)")  # dies before reading
    rc, _, err = run("simulate", config, "--out", tmp_path / "out")
    assert rc == 0, err
    assert _pngs(tmp_path / "out") == want


def test_terminate_all_ends_every_helper(monkeypatch):
    monkeypatch.setenv(helper.ENV, "1")
    started = [helper.start() for _ in range(2)]
    procs = [h._proc for h in started if h is not None]
    assert procs, "no helper started"
    helper.terminate_all()
    assert all(p.poll() is not None for p in procs)
    assert helper._LIVE == []
