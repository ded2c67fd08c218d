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
