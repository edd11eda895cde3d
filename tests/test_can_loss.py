"""Loss and disorder on the motor bus (issue 13, item 8).

The plant loses, duplicates and delays a seeded fraction of the CAN frames in both directions
(``--can-loss/--can-dup/--can-delay/--can-seed``): a lost or delayed command leaves its ESC on the
previous command; a lost ESC status is filled by the autopilot with that ESC's previous one when the
step's end-of-step MARK comes. The detector must not isolate a motor and the hover must hold.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from evtol.wire.motor_bus import BusImpairment, Fate, FateDrawer
from evtol.wire.motor_bus.impairment import DOWN, UP
from tests.procs import stack, wait


def test_fates_are_a_pure_function_of_seed_direction_step_and_attempt() -> None:
    imp = BusImpairment(loss=0.05, duplicate=0.01, delay=0.01, max_delay_steps=3, seed=4)
    a, b = FateDrawer(imp), FateDrawer(imp)
    b.draw(UP, 9, 0, 6)  # another draw in between changes nothing
    for step in (0, 1, 12345, 2**40):
        fa, da = a.draw(DOWN, step, 0, 12)
        fb, db = b.draw(DOWN, step, 0, 12)
        assert np.array_equal(fa, fb) and np.array_equal(da, db)
    fate, delay = a.draw(DOWN, 7, 0, 200_000)
    share = np.bincount(fate, minlength=4) / len(fate)
    assert share[Fate.LOST] == pytest.approx(0.05, abs=0.003)
    assert share[Fate.DUPLICATED] == pytest.approx(0.01, abs=0.002)
    assert share[Fate.DELAYED] == pytest.approx(0.01, abs=0.002)
    assert set(delay[fate == Fate.DELAYED].tolist()) == {1, 2, 3} and not delay[fate != Fate.DELAYED].any()
    assert not np.array_equal(a.draw(DOWN, 7, 1, 64)[0], a.draw(DOWN, 7, 0, 64)[0])  # a republished step
    assert not np.array_equal(a.draw(UP, 7, 0, 64)[0], a.draw(DOWN, 7, 0, 64)[0])
    assert not BusImpairment().active


@pytest.mark.parametrize("bad", [dict(loss=-0.1), dict(loss=1.5), dict(loss=float("nan")), dict(loss=0.6, delay=0.6),
                                 dict(max_delay_steps=0), dict(seed=-1), dict(duplicate=True)])
def test_bad_impairment_settings_are_refused(bad) -> None:
    with pytest.raises(ValueError, match="CAN"):
        BusImpairment(**bad)


def test_the_plant_cli_refuses_bad_can_impairment_with_one_line(tmp_path) -> None:
    log = tmp_path / "plant.log"
    with stack() as st:
        p = st.plant("--air-start", "10", "--duration", "1", "--can-loss", "0.7", "--can-delay", "0.7", log=log)
        assert wait(p, 60) == 2
    lines = log.read_text().strip().splitlines()
    assert len(lines) == 1 and "loss + duplicate + delay" in lines[0], lines


def test_hover_holds_for_60_s_with_5_percent_can_loss_and_no_false_detection(tmp_path) -> None:
    """5% of the frames lost both ways (plus 1% duplicated and 1% delayed by 1..3 steps), 60 s of hover in
    lockstep at maximum speed, with case 3's pitch-rate gust at the start (so the controller works) and ESC
    telemetry noise (so the detector's margins are real): no motor isolated, altitude band under 0.2 m,
    and the counters account for every lost frame."""
    mpath, rec, ap_log = tmp_path / "m.json", tmp_path / "r.npz", tmp_path / "ap.log"
    with stack() as st:
        plant = st.plant("--air-start", "10", "--duration", "60", "--speed-factor", "max", "--can-loss", "0.05",
                         "--can-dup", "0.01", "--can-delay", "0.01", "--can-seed", "13", "--pitch-rate-deg-s",
                         "-2.9", "--esc-speed-noise", "0.05", "--esc-power-noise", "200", "--seed", "7",
                         "--metrics-json", str(mpath), "--record", str(rec), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "5", log=ap_log)
        assert wait(plant, 400) == 0, (tmp_path / "plant.log").read_text()[-3000:]
    m = json.loads(mpath.read_text())
    link, can_ = m["link"], m["link"]["can"]
    down, up = can_["impairment"]["down"], can_["impairment"]["up"]
    z = np.load(rec)["x"][:, 11]  # x12, vertical position (up), m
    band = float(z.max() - z.min())
    text = ap_log.read_text()
    reports = re.findall(r"CAN: (\d+) ESC status\(es\) lost so far", text)
    print(f"altitude band {band:.2e} m; statuses: {down['frames']} sent, {down['lost']} lost, "
          f"{down['duplicated']} duplicated, {down['delayed']} delayed; commands: {up['frames']} sent, "
          f"{up['lost']} lost, {up['duplicated']} duplicated, {up['delayed']} delayed, {can_['commands_held']} held; "
          f"late {link['commands_late']}, duplicate {link['commands_duplicate']}; autopilot filled "
          f"{reports[-1] if reports else 0} (last report); resends {link['resends']}")
    assert link["steps"] == 60_000
    assert "lost power" not in text, [ln for ln in text.splitlines() if "lost power" in ln]
    assert band < 0.2
    # the counters say what was lost: about 5% each way, every lost or delayed command held on its ESC
    assert down["lost"] == pytest.approx(0.05 * down["frames"], rel=0.05)
    assert up["frames"] >= 6 * 60_000 and up["lost"] == pytest.approx(0.05 * up["frames"], rel=0.05)
    assert down["duplicated"] > 0 and down["delayed"] > 0 and up["duplicated"] > 0 and up["delayed"] > 0
    assert can_["commands_held"] == up["lost"] + up["delayed"]
    assert link["commands_late"] >= up["delayed"] - 6  # a delayed command arrives after its step
    assert reports and int(reports[-1]) > 0.5 * down["lost"] * 0.9  # the autopilot filled the lost statuses
