"""The daemon seeds the hover throttle estimator from the autopilot's own value at connection.

Against a link with no autopilot behind it the parameter is not answered: the config's value is
kept, said in the log; against the emulated ArduCopter (``companion-sitl serve``) whose hover
throttle is 18 % below the config's, the autopilot's value is taken and the gap is a warning.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from companion.daemon import Daemon
from companion.io.mavlink_link import MavlinkLink
from tests.companion.io.test_mavlink_link import run
from tests.companion.io.test_params import serve
from tests.companion.test_daemon_guard import config
from tests.readiness import BACKSTOP_S


def test_that_an_unanswered_hover_throttle_keeps_the_config_s_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    async def body() -> tuple[float, float]:
        async with MavlinkLink("udpin://127.0.0.1:0", target_system=1, target_component=1) as link:
            cfg = config()
            model = cfg.thrust_model(autopilot_tilt_compensation=True)
            got = await Daemon(cfg, "").seeded_thrust_model(link, model)
            return got.hover_throttle, model.hover_throttle

    with caplog.at_level(logging.INFO, logger="companion"):
        seeded, configured = run(body())
    assert seeded == configured
    (record,) = [r for r in caplog.records if "hover_throttle_seed" in r.getMessage()]
    assert record.levelno == logging.WARNING
    assert "MOT_THST_HOVER not read (the autopilot did not answer" in record.getMessage()
    assert f"the configured {configured:.3f} is used" in record.getMessage()


@pytest.mark.integration
def test_that_the_autopilot_s_hover_throttle_seeds_the_core_and_an_18_percent_gap_is_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def body() -> tuple[float, float]:
        async with MavlinkLink("udpin://127.0.0.1:0", target_system=1, target_component=1) as link:
            assert link.local_address is not None
            proc = serve(tmp_path, link.local_address[1], "ardupilot", more="true_hover_throttle: 0.3")
            try:
                await link.wait_for(lambda m: m.get_type() == "HEARTBEAT", BACKSTOP_S, "HEARTBEAT")
                cfg = config()
                model = cfg.thrust_model(autopilot_tilt_compensation=True)
                got = await Daemon(cfg, "").seeded_thrust_model(link, model)
                off = config().model_copy(
                    update={"hover_estimation": cfg.hover_estimation.model_copy(update={"enabled": False})}
                )
                kept = await Daemon(off, "").seeded_thrust_model(link, model)
                return got.hover_throttle, kept.hover_throttle
            finally:
                proc.terminate()
                proc.communicate(timeout=10.0)

    with caplog.at_level(logging.INFO, logger="companion"):
        seeded, kept = run(body())
    learnt = 0.3  # what the emulated ArduCopter answers: its true hover throttle (MOT_HOVER_LEARN)
    assert seeded == pytest.approx(learnt, abs=1e-6)
    assert kept == config().vehicle.hover_throttle  # estimation off: read and said, not used
    said = [r for r in caplog.records if "hover_throttle_seed" in r.getMessage()]
    assert (
        said[0].levelno == logging.WARNING
        and "-18 % from the configured vehicle.hover_throttle" in said[0].getMessage()
    )
    assert "not used: hover_estimation is off" in said[1].getMessage()
