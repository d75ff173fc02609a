"""The rig API: auth, validation (4xx with a message, never 500), servo endpoints, change tokens."""

from __future__ import annotations

import pytest

from tests.conftest import wait_for

MUTATING = [
    ("/v1/jog", {"pose": {"alpha": 10}}),
    ("/v1/home", None),
    ("/v1/estop", None),
    ("/v1/torque", {"on": True}),
    ("/v1/reboot", {"axes": ["beta"]}),
    ("/v1/sessions", {"name": "x", "plan": "tiny-8"}),
    ("/v1/sessions/x/pause", None),
    ("/v1/sessions/x/resume", None),
    ("/v1/sessions/x/abort", None),
]


def test_actions_that_move_or_change_need_the_token(rig):
    for path, body in MUTATING:
        r = rig.post(path, body, auth=False)
        assert r.status_code == 401, path
        r = rig.client.post(path, json=body, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and r.json()["detail"] == "wrong token", path
    # nothing was done: no session, servos where they were, torque still on
    assert rig.client.get("/v1/sessions").json() == []
    assert all(s["torque_enable"] == 1 for s in rig.emu.control.state()["servos"].values())


def test_bad_input_is_a_4xx_that_says_what_is_wrong(rig):
    before = rig.emu.control.state()["servos"]["2"]["goal_position"]
    r = rig.post("/v1/jog", {"pose": {"beta": 120}})
    assert r.status_code == 422 and "beta=120.0° is outside its soft limits" in r.json()["detail"]
    assert rig.emu.control.state()["servos"]["2"]["goal_position"] == before
    r = rig.post("/v1/jog", {"pose": {"delta": 1}})
    assert r.status_code == 422 and "delta" in r.text
    # malformed plans
    r = rig.post("/v1/sessions", {"name": "p1", "plan": {"name": "empty"}})
    assert r.status_code == 422 and "exactly one of `grid`" in r.text
    r = rig.post("/v1/sessions", {"name": "p1", "plan": {"poses": [{"alpha": "left"}]}})
    assert r.status_code == 422 and "alpha" in r.text
    r = rig.post("/v1/sessions", {"name": "p1", "plan": {"poses": [{"alpha": 0, "beta": 95}]}})
    assert r.status_code == 422 and "beta=95.0° outside" in r.json()["detail"]
    r = rig.post("/v1/sessions", {"name": "p1", "plan": "no-such-plan"})
    assert r.status_code == 404 and "built-in plans: tiny-8" in r.json()["detail"]
    r = rig.post("/v1/sessions", {"name": "../evil", "plan": "tiny-8"})
    assert r.status_code == 422 and "name" in r.text
    # unknown sessions
    assert rig.client.get("/v1/sessions/nope").status_code == 404
    r = rig.post("/v1/sessions/nope/resume")
    assert r.status_code == 404 and "unknown session 'nope'" in r.json()["detail"]
    assert rig.post("/v1/sessions/nope/pause").status_code == 404
    assert rig.client.get("/v1/sessions/nope/frames/0/image").status_code == 404
    assert rig.post("/v1/plans/estimate", {"plan": {"grid": {"alpha": {"start": 0, "stop": 10,
                                                                        "step": -1}}}}).status_code == 422
    assert rig.client.get("/v1/status", params={"wait": 99}).status_code == 422
    # fuzzed inputs that used to be 500s: a step so small the value count overflows
    r = rig.post("/v1/plans/estimate", {"plan": {"grid": {"alpha": {"start": 0, "stop": 1, "step": 2.2e-311}}}})
    assert r.status_code == 422 and "more than 20000 values" in r.text
    r = rig.post("/v1/plans/estimate", {"plan": {"poses": [{"alpha": 0}] * 20_001}})
    assert r.status_code == 422 and "20000" in r.text


def test_estimate_needs_the_token_and_is_linear_in_the_pose_count(rig, move_time_calls):
    import random


    plan = {"poses": [{"alpha": random.uniform(-170, 170), "beta": random.uniform(0, 60),
                       "lambda": random.uniform(20, 70)} for _ in range(4320)]}
    r = rig.post("/v1/plans/estimate", {"plan": plan}, auth=False)
    assert r.status_code == 401
    calls = move_time_calls
    r = rig.post("/v1/plans/estimate", {"plan": plan})
    assert r.status_code == 200 and r.json()["frames"] == 4320
    assert calls[0] <= 2 * 4320  # was n²/2 move-time evaluations (46 s of CPU for 4,320 poses)
    # a built-in plan's estimate is open (the dashboard shows it before any action) and cached
    a = rig.client.get("/v1/plans/paper-72/estimate")
    assert a.status_code == 200 and a.json()["frames"] == 72
    before = calls[0]
    assert rig.client.get("/v1/plans/paper-72/estimate").json() == a.json() and calls[0] == before
    assert rig.client.get("/v1/plans/no-such/estimate").status_code == 404
    before = calls[0]  # the densest built-in is swept too: linear in its 2,016 poses
    assert rig.client.get("/v1/plans/dense-2016/estimate").json()["frames"] == 2016
    assert calls[0] - before <= 2 * 2016


def test_servo_states_jog_torque_and_estimate(rig):
    servos = rig.client.get("/v1/servos").json()
    assert [s["axis"] for s in servos] == ["alpha", "beta", "gamma", "lambda"]
    assert {"present_position_deg", "goal_position_deg", "moving", "temperature_c", "voltage_v",
            "hardware_error_names", "torque_enabled"} <= set(servos[0])
    r = rig.post("/v1/jog", {"pose": {"alpha": 45, "lambda": 60}})
    assert r.status_code == 200
    assert abs(r.json()["measured"]["alpha"] - 45) <= 0.5
    r = rig.post("/v1/jog", {"pose": {"alpha": -15}, "relative": True})
    assert abs(r.json()["measured"]["alpha"] - 30) <= 0.5
    assert rig.emu.control.servo(1)["goal_position"] == rig.ctl.config.axes["alpha"].deg_to_ticks(30)
    assert rig.post("/v1/torque", {"on": False}).status_code == 200
    assert all(s["torque_enable"] == 0 for s in rig.emu.control.state()["servos"].values())
    r = rig.post("/v1/jog", {"pose": {"alpha": 0}})
    assert r.status_code == 409 and "torque is off" in r.json()["detail"]
    assert rig.post("/v1/torque", {"on": True}).status_code == 200
    est = rig.post("/v1/plans/estimate", {"plan": "paper-72"}).json()
    assert est["frames"] == 72 and est["backgrounds"] == 2 and est["total_s"] > est["motion_s"] > 0
    assert "paper-72" in rig.client.get("/v1/plans").json()


def test_status_change_tokens_return_only_what_changed(rig):
    full = rig.client.get("/v1/status").json()
    assert set(full["changed"]) == {"servos", "session", "sessions", "estop"}
    token = full["token"]
    # nothing changes while idle and still: a long poll times out empty
    quiet = rig.client.get("/v1/status", params={"since": token, "wait": 0.3}).json()
    assert quiet["changed"] == [] and quiet["servos"] is None
    rig.post("/v1/jog", {"pose": {"gamma": 20}})
    moved = rig.client.get("/v1/status", params={"since": quiet["token"], "wait": 5}).json()
    assert "servos" in moved["changed"] and "session" not in moved["changed"]
    assert moved["session"] is None
    gamma = next(s for s in moved["servos"] if s["axis"] == "gamma")
    assert abs(gamma["present_position_deg"] - 20) <= 0.5
    rig.post("/v1/sessions", {"name": "tok", "plan": "tiny-8"})
    rig.wait_finished("tok")
    after = rig.client.get("/v1/status", params={"since": moved["token"]}).json()
    assert "session" in after["changed"] and after["session"]["name"] == "tok"
    assert after["session"]["exit_status"] == "success"
    # tokens are "<epoch>-<counter>"; one of another epoch (kept across a restart) gets everything
    epoch, counter = after["token"].rsplit("-", 1)
    assert epoch == rig.ctl.feed.epoch and int(counter) > 1
    stale = rig.client.get("/v1/status", params={"since": f"0{epoch}-{counter}", "wait": 5}).json()
    assert set(stale["changed"]) == {"servos", "session", "sessions", "estop"} and stale["token"] == after["token"]
    r = rig.client.get("/v1/status", params={"since": "no spaces allowed"})
    assert r.status_code == 422 and "since" in r.text


def test_the_controller_is_the_sessions_host(rig):
    from lightdome.rig.host import SessionHost

    assert isinstance(rig.ctl, SessionHost)


def test_second_opener_of_the_bus_is_refused(rig):
    from lightdome.hardware.dynamixel import DynamixelBus
    from lightdome.hardware.errors import PortBusy

    with pytest.raises(PortBusy):
        DynamixelBus(str(rig.emu.link)).open()
    wait_for(lambda: rig.client.get("/healthz").json()["ok"], 5, what="rig still healthy")


def test_a_stuck_servo_is_a_move_timeout_not_a_hang(rig):
    rig.emu.control.set_faults(stuck={3: True})
    r = rig.post("/v1/jog", {"pose": {"gamma": 40}})
    assert r.status_code == 504
    assert "did not finish" in r.json()["detail"] and "gamma" in r.json()["detail"]
    rig.emu.control.clear_faults()
