"""Processor in the loop (issue 27 item 1): the exported firmware on the emulated core drives the plant."""

import json

import numpy as np
import pytest

from hcci_mpc.cli.main import main

pytestmark = [pytest.mark.needs_compiler, pytest.mark.usefixtures("daqp_csrc")]


def _toolchain_or_skip():
    from hcci_mpc.bench.ecu import toolchain

    why = toolchain()
    if why:
        pytest.skip(why)


@pytest.mark.slow
@pytest.mark.parametrize(("step", "precision"), [("c-step-rti-daqp", "single"), ("c-step-daqp", "double")])
def test_the_firmware_closes_the_loop_and_stays_with_the_host_build(model, step, precision):
    from hcci_mpc.bench.pil import PilRequest, run_pil
    from hcci_mpc.embedded.steps import STEPS
    from hcci_mpc.problem.cases import get_case
    from hcci_mpc.sim.closed_loop import run_closed_loop
    from hcci_mpc.sim.plants import make_plant

    _toolchain_or_skip()
    n = 12 if precision == "single" else 6  # software double: 20x the instructions to emulate
    req = PilRequest(step, 2, "engine", "m7", precision, cycles=n)
    doc = run_pil(model, req)
    per = doc["per_cycle"]
    assert len(per["instructions"]) == n and min(per["instructions"]) > 1_000
    assert set(per["status"]) <= {"solved"} and doc["pil"]["statuses"] == {"solved": n}
    # the firmware's moves are the host build's on the same outputs (another compiler, the same precision)
    assert doc["largest_move_difference_vs_host_build"] <= (1e-3 if precision == "single" else 1e-9)
    assert doc["loops_stay_together"]
    # and the loop the firmware closed is the host double C step's closed loop, to the build's precision
    cfg = get_case(2).config()
    host = run_closed_loop(make_plant("engine", model, cfg, 0), STEPS.get(step).make(model, cfg), get_case(2).reference(n, 0))
    assert np.max(np.abs(np.asarray(per["u"]) - host.u)) <= (1e-2 if precision == "single" else 1e-8)
    assert doc["worst_us_at_worst_cpi"] == pytest.approx(doc["instructions"]["max"] * 1.5 / 480.0)
    assert doc["overruns"] == {"counted_by_the_firmware": 0, "counted_by_the_harness": 0}  # far within the deadline
    assert doc["deadline_us"] == pytest.approx(0.25 * 120e6 / 1800)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--rpm", "0"], "--rpm"),
        (["--profile", "m4-168", "--target", "m7"], "not --target m7"),
        (["--controller", "c-step-nope"], "--controller"),
        (["--cycles", "1"], "--cycles"),
        (["--share", "1.5"], "share must be in (0, 1]"),
        (["--rpm", "1"], "--rpm"),  # a deadline past the 32-bit clock's range was an OverflowError
        (["--share", "0"], "share must be in (0, 1]"),
    ],
)
def test_bad_values_exit_2_with_one_line_naming_the_field(args, message, capsys, tmp_path):
    out = tmp_path / "pil.json"
    assert main(["pil", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "\n".join(err)
    assert not out.exists()


@pytest.mark.slow
def test_the_command_prints_the_loop_and_writes_its_cycles(tmp_path, capsys):
    _toolchain_or_skip()
    out = tmp_path / "pil.json"
    assert main(["pil", "--controller", "c-step-daqp", "--cycles", "6", "--rpm", "2500", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "firmware on the emulated Cortex-M7" in text and "at 2500 rpm" in text and "together" in text
    doc = json.loads(out.read_text())
    assert doc["request"]["rpm"] == 2500 and len(doc["per_cycle"]["u"]) == 6


@pytest.mark.slow
def test_the_firmware_counts_its_own_overruns_against_its_clock(model):
    """A deadline no step can meet (a millionth of the cycle): the step's own counter, read off the firmware's clock,
    counts every cycle, as the harness does from the instruction counts (at the profile's share, none: above)."""
    from hcci_mpc.bench.pil import PilRequest, run_pil

    _toolchain_or_skip()
    tight = run_pil(model, PilRequest("c-step-daqp", 2, "elm", "m7", "single", cycles=5, share=1e-6))
    assert tight["overruns"] == {"counted_by_the_firmware": 5, "counted_by_the_harness": 5}
    assert tight["pil"]["statuses"] == {"solved": 5}  # an overrun is counted, not a failure of the step


def test_without_a_compiler_pil_writes_nothing_over_an_earlier_out(tmp_path, capsys, monkeypatch):
    """The hostile pass: with no ARM compiler, --out was overwritten with a stub before the exit 2."""
    from hcci_mpc.bench import ecu

    monkeypatch.setenv("HCCI_MPC_ARM_GCC", str(tmp_path / "no-such-gcc"))
    ecu.arm_toolchain.cache_clear()
    out = tmp_path / "kept.json"
    out.write_text('{"precious": 1}')
    try:
        assert main(["pil", "--cycles", "3", "--out", str(out)]) == 2
    finally:
        ecu.arm_toolchain.cache_clear()
    assert out.read_text() == '{"precious": 1}'
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "HCCI_MPC_ARM_GCC" in err[0]


@pytest.mark.slow
def test_ctrl_c_during_the_emulation_interrupts_it(tmp_path, model):
    """unicorn's callbacks swallowed KeyboardInterrupt: a Ctrl-C in the middle of the emulated step finished the
    run. Now the emulation stops and the interrupt reaches the caller."""
    import signal

    from hcci_mpc.bench.ecu import Emulated, build_elf
    from hcci_mpc.embedded.export import export_c
    from hcci_mpc.problem.cases import get_case

    _toolchain_or_skip()
    export_c(model, get_case(2).config(), tmp_path / "fw", "double", case=2, cycles=40, step="c-step-rti-daqp")
    em = Emulated(build_elf(tmp_path / "fw", "m7", "-O2"), "m7")  # the double replay: 40 x 1.6 M instructions

    def interrupt(signum, frame):
        signal.raise_signal(signal.SIGINT)  # as a Ctrl-C arrives: a SIGINT while the emulator runs

    old = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 0.5)
    try:
        with pytest.raises(KeyboardInterrupt):
            em.call("hcci_replay", 40)  # 40 x 1.6 M instructions (a minute): interrupted after 0.5 s, or it fails
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert em.count < 40 * 1_600_000  # it stopped early
