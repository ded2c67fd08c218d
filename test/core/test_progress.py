"""Progress on stderr: plain stage lines when stderr is not a terminal, nothing on stdout."""
from hregnet_core.progress import StageLines, progress


def test_progress_off_a_terminal_writes_one_line_at_the_start_and_one_at_the_end(capsys):
    items = list(progress(range(250), desc="simulating 00", unit="scan"))
    out, err = capsys.readouterr()
    assert items == list(range(250)) and out == ""
    lines = err.splitlines()
    assert "\r" not in err and len(lines) == 2
    assert lines[0] == "simulating 00: started of 250 scan"
    assert lines[1].startswith("simulating 00: 250 scan in ")


def test_progress_counts_updates_and_reports_the_postfix_once_closed(capsys):
    bar = progress(total=3, desc="replay", unit="scan")
    assert isinstance(bar, StageLines)
    for _ in range(3):
        bar.update()
        bar.set_postfix(odometry=2, refresh=False)
    bar.close()
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and lines[1].startswith("replay: 3 scan in ")
    assert lines[1].endswith(", odometry 2")


def test_progress_disabled_writes_nothing(capsys):
    assert list(progress([1, 2], desc="quiet", enabled=False)) == [1, 2]
    assert capsys.readouterr() == ("", "")


def test_a_long_stage_off_a_terminal_writes_its_count_every_heartbeat(capsys, monkeypatch):
    from hregnet_core import progress as module

    clock = iter(float(t) for t in range(0, 10_000, 25))  # 25 s per call of the clock
    monkeypatch.setattr(module.time, "monotonic", lambda: next(clock))
    items = list(progress(range(8), desc="epoch 1/1", unit="it"))
    assert items == list(range(8))
    lines = capsys.readouterr().err.splitlines()
    # 25 s per item: a count line at least HEARTBEAT_S (60 s) after the one before
    middle = lines[1:-1]
    assert lines[0] == "epoch 1/1: started of 8 it" and lines[-1].startswith("epoch 1/1: 8 it in")
    assert middle[0] == "epoch 1/1: 3 of 8 it in 75 s, about 125 s left"
    assert len(middle) == 2 and middle[1].startswith("epoch 1/1: 6 of 8 it in 150 s")
    bar = progress(total=None, desc="replay", unit="scan")
    for _ in range(3):
        bar.update()
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert lines[1] == "replay: 3 scan in 75 s" and len(lines) == 3
