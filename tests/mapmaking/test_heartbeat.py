"""The PCG heartbeat: a progress line now and then when the bars are off."""
from qubic_cl.mapmaking.heartbeat import Heartbeat, pcg_progress


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_one_line_per_interval_with_the_rate_so_far():
    clock, lines = Clock(), []
    hb = Heartbeat(lines.append, "PCG x4", total=500, every_s=60, clock=clock)
    for _ in range(10):                          # 25 s per iteration
        clock.t += 25
        hb.update(1)
        hb.set_postfix(active=4, residual="1.00e-03")
    # lines after iterations 3 (75 s), 6 (150 s: 75 s after the last) and 9 (225 s)
    assert len(lines) == 3
    assert lines[0] == ("  PCG x4: iteration 3 of at most 500, active 4, residual 1.00e-03; "
                        "25.0 s per iteration, 75 s so far")
    assert lines[2].startswith("  PCG x4: iteration 9 of") and "225 s so far" in lines[2]
    hb.close()


def test_no_line_before_the_first_iteration_or_the_interval():
    clock, lines = Clock(), []
    hb = Heartbeat(lines.append, "PCG", total=10, every_s=60, clock=clock)
    clock.t += 1000
    hb.set_postfix(residual="1")                 # no iteration done yet
    hb.update(1)
    assert lines == []
    hb.set_postfix(residual="0.5")
    assert len(lines) == 1 and "iteration 1 of at most 10" in lines[0]


def test_sink_choice():
    assert isinstance(pcg_progress(10, "PCG", False, print), Heartbeat)
    for progress, beat in ((True, print), (False, None)):
        bar = pcg_progress(10, "PCG", progress, beat)
        assert not isinstance(bar, Heartbeat) and bar.disable is (not progress)
        bar.close()


def test_resumed_solve_counts_from_the_checkpoint_and_times_this_run():
    from qubic_cl.mapmaking.heartbeat import resumed_at
    clock, lines = Clock(), []
    hb = Heartbeat(lines.append, "PCG x16", total=500, every_s=60, clock=clock)
    resumed_at(hb, 30)                           # done by an earlier run
    clock.t += 1000
    hb.set_postfix(residual="1")                 # no iteration of this run yet
    assert lines == []
    for _ in range(3):                           # 25 s per iteration
        clock.t += 25
        hb.update(1)
    hb.set_postfix(residual="2.00e-03")
    assert lines == ["  PCG x16: iteration 33 of at most 500 (resumed at 30), residual "
                     "2.00e-03; 358.3 s per iteration, 1075 s so far"]
    resumed_at(None, 5)                          # no sink: nothing to tell


def test_resumed_bar_jumps_to_the_checkpoint(capsys):
    from qubic_cl.mapmaking.heartbeat import resumed_at
    bar = pcg_progress(100, "PCG", True)         # a tqdm bar (on stderr)
    resumed_at(bar, 12)
    bar.update(1)
    assert bar.n == 13
    bar.close()
