"""The service's params file (companion.config.params): the shipped file, every kind of refusal with
its message, path resolution, the calibration check, --help-params and --check's printout."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import tomllib
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import params as cfg
from companion.config.airframe import AIRFRAME_FIELDS, X500_V1
from companion.config.fields import ALL_TABLES, TABLES
from companion.config.response import RESPONSE_FIELDS, ResponseSettings
from companion.config.text import table_docs, toml_value
from companion.core.assemble import check_against_calibration
from companion.detect.config import DETECTOR_FIELDS, DetectorConfig
from companion.errors import ConfigError

SHIPPED = REPO / "params" / "x500_v1.toml"
ENV: dict[str, str] = {}
"""No $STATE_DIRECTORY: the state directory is ./companion-state (tests chdir to tmp_path)."""


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)


def write(tmp_path: Path, body: str, name: str = "v.toml") -> Path:
    p = tmp_path / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(body)
    return p


def load(path: Path, environ: dict[str, str] | None = None) -> cfg.Settings:
    return cfg.load_settings(path, environ=ENV if environ is None else environ)


# --- the shipped file ----------------------------------------------------------------------


def test_shipped_file_is_the_installed_one_and_loads_as_the_defaults(tmp_path: Path) -> None:
    assert cfg.shipped_params_path().read_bytes() == SHIPPED.read_bytes()
    s = load(SHIPPED)
    assert s.path == SHIPPED
    assert s.vehicle == cfg.VehicleSettings()
    assert s.can == cfg.CanSettings()
    assert s.throttle == cfg.ThrottleSettings()
    assert s.mavlink == cfg.MavlinkSettings()
    assert s.model == cfg.ModelSettings()
    assert s.response == ResponseSettings()
    assert s.response.policy == "advisory"  # nothing acts unless the operator says so
    assert s.log == cfg.LogSettings()
    assert s.safety == X500_V1
    assert s.mqtt == dataclasses.replace(cfg.MqttSettings(), vehicle_id="x500_v1")
    assert s.state_directory == tmp_path / "companion-state"
    assert s.recorder.directory == tmp_path / "companion-state" / "recordings"


def test_shipped_file_is_valid_for_the_shipped_model() -> None:
    model, cal = check_against_calibration(load(SHIPPED))
    assert model.name == "rnn-1x72.npz"
    assert cal.name == "rnn-1x72.calibration.json"
    assert model.is_file()
    assert cal.is_file()


def test_shipped_file_is_generated_from_the_field_tables() -> None:
    # Regenerate with: .venv/bin/python -c "import sys; from companion.config.params import
    # params_template; sys.stdout.write(params_template())" > params/x500_v1.toml
    assert SHIPPED.read_text() == cfg.params_template()


def test_every_field_is_in_the_shipped_file_under_its_table_with_its_range() -> None:
    text = SHIPPED.read_text()
    doc = tomllib.loads(text)
    for t in table_docs():
        assert set(doc[t.name]) == set(t.fields), t.name
        section = text.split(f"\n[{t.name}]\n", 1)[1].split("\n[", 1)[0]
        for key, spec in t.fields.items():
            assert re.search(rf"^{key} = ", section, re.M), (t.name, key)
            if spec.kind in ("int", "float"):
                assert f"Range {spec.low:g}..{spec.high:g}" in text, (t.name, key)
            for choice in spec.choices:
                assert choice in section, (t.name, key, choice)


def test_the_field_tables_describe_exactly_the_dataclasses() -> None:
    assert list(ALL_TABLES) == [*TABLES, "response", "safety"]
    assert ALL_TABLES["response"].fields is RESPONSE_FIELDS
    assert ALL_TABLES["safety"].fields is AIRFRAME_FIELDS
    for name, t in ALL_TABLES.items():
        assert t.name == name
        assert [f.name for f in dataclasses.fields(t.cls)] == list(t.fields), name
        defaults = t.cls()
        for key, spec in t.fields.items():
            assert spec.name == key, (name, key)
            assert spec.default == getattr(defaults, key), (name, key)
            assert spec.doc, (name, key)
    settings_tables = {f.name for f in dataclasses.fields(cfg.Settings)}
    assert settings_tables == {"path", *[t.name for t in table_docs()], "state_directory"}


def test_help_params_lists_every_field_with_default_and_range() -> None:
    text = cfg.params_help()
    for t in table_docs():
        section = text.split(f"\n[{t.name}]\n", 1)[1].split("\n[", 1)[0]
        for key, spec in t.fields.items():
            assert re.search(rf"^  {key} = ", section, re.M), (t.name, key)
            if spec.kind in ("int", "float"):
                assert f"Range {spec.low:g}..{spec.high:g}" in section, (t.name, key)
    assert "[detector]" in text  # says why there is none


# --- the docs' tables and the detector's specs ----------------------------------------------


def _doc_rows(doc: str, header: str) -> dict[str, list[str]]:
    """The rows of the markdown table whose header line is ``header``, by their first cell."""
    lines = (REPO / "docs" / doc).read_text().splitlines()
    rows: dict[str, list[str]] = {}
    for line in lines[lines.index(header) + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def test_the_docs_list_every_table_in_file_order() -> None:
    rows = _doc_rows("configuration.md", "| table | what | read by |")
    assert list(rows) == [f"`[{name}]`" for name in ALL_TABLES]


@pytest.mark.parametrize(
    ("doc", "header", "table"),
    [
        ("safety.md", "| key | unit | range | X500 v1 | from |", "safety"),
        ("response.md", "| key | unit | range | default | meaning |", "response"),
    ],
)
def test_the_docs_field_tables_are_the_specs(doc: str, header: str, table: str) -> None:
    rows = _doc_rows(doc, header)
    specs = ALL_TABLES[table].fields
    assert list(rows) == list(specs)
    for key, spec in specs.items():
        unit, allowed, default = rows[key][:3]
        assert unit == spec.unit or (not spec.unit and unit in ("", "1", "bool")), (doc, key)
        if spec.kind in ("int", "float"):
            assert allowed.startswith(f"{spec.low:g}..{spec.high:g}"), (doc, key)
            assert float(default) == spec.default, (doc, key)
        elif spec.kind == "choice":
            assert allowed == ", ".join(spec.choices), (doc, key)
            assert default == spec.default, (doc, key)
        else:
            assert default == toml_value(spec.default), (doc, key)


def test_every_detector_config_field_has_a_spec() -> None:
    assert [f.name for f in dataclasses.fields(DetectorConfig)] == list(DETECTOR_FIELDS)
    default = DetectorConfig()
    for key, spec in DETECTOR_FIELDS.items():
        assert spec.name == key
        assert spec.default == getattr(default, key), key
        assert spec.doc, key
        if spec.kind in ("int", "float"):
            assert spec.admits(spec.default), key


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"confirm_samples": 0}, r"confirm_samples = 0 is outside 1\.\.1000 samples$"),
        ({"idle_throttle": 1.0}, r"idle_throttle = 1\.0 is outside \[0, 1\)$"),
        ({"rpm_floor": 0.0}, r"rpm_floor = 0\.0 is outside > 0 rpm$"),
        ({"common_cause_window_s": -0.1}, r"common_cause_window_s = -0\.1 is outside >= 0 s$"),
        ({"target_false_faults_per_hour": 1.0}, r"is outside \(0, 1\) 1/h$"),
        ({"error_jump": 0}, r"error_jump = 0 is outside >= 1$"),
        ({"spool_up_s": float("nan")}, r"spool_up_s = nan is outside 0\.\.10 s$"),
        ({"not_monitoring_s": 0.5}, r"not_monitoring_s \(0\.5 s\) must be longer than spool_up"),
        ({"stall_throttle": 0.05}, r"stall_throttle \(0\.05\) must be at least idle_throttle"),
    ],
)
def test_the_detector_config_is_refused_by_its_specs(change: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=rf"^detector config: .*{match}"):
        DetectorConfig(**change)


def test_the_detector_config_accepts_what_it_always_did() -> None:
    # the bounds are a comparison only, as the hand-written checks were: an unbounded side
    # admits infinity, an integer for a float is fine
    DetectorConfig(rpm_floor=math.inf, telemetry_timeout_s=math.inf, error_jump=10**9)
    DetectorConfig(idle_throttle=0, stall_throttle=1, spool_up_s=0, not_monitoring_s=1e-9)


# --- refusals ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("[vehicel]\nname = 'x'\n", r"unknown table \[vehicel\] \(known: vehicle, can"),
        ("name = 'x'\n", r"unknown table \[name\]"),
        ("[vehicle]\nmotors = 4\n", r"unknown key vehicle\.motors \(known: name, n_motors"),
        (
            "[response]\npolicy_ = 'land'\n",
            r"unknown key response\.policy_ \(known: policy, min_height_m",
        ),
        ("[safety]\nmass = 2.0\n", r"unknown key safety\.mass \(known: mass_kg, drag_coeff"),
        ("[detector]\nconfirm_samples = 3\n", r"\[detector\] table is not allowed: the detector's"),
        ("vehicle = 3\n", r"vehicle must be a table"),
        # wrong types
        (
            "[vehicle]\nn_motors = 4.0\n",
            r"vehicle\.n_motors must be an integer in 1\.\.12, got 4\.0",
        ),
        ("[vehicle]\nn_motors = true\n", r"vehicle\.n_motors must be an integer"),
        ("[mqtt]\nstatus_hz = '2'\n", r"mqtt\.status_hz must be a number in 1\.\.2 Hz, got '2'"),
        ("[mqtt]\nenabled = 1\n", r"mqtt\.enabled must be true or false, got 1"),
        ("[can]\nbus = 0\n", r"can\.bus must be a string, got 0"),
        ("[vehicle]\nmotor_order = 1\n", r"vehicle\.motor_order must be a list of integers"),
        ("[vehicle]\nmotor_order = [1, 2, 3, 4.5]\n", r"vehicle\.motor_order\[3\] must be an int"),
        ("[model]\nmodel = 3\n", r"model\.model must be a string"),
        (
            "[response]\nmax_attempts = 2.5\n",
            r"response\.max_attempts must be an integer in 1\.\.20, got 2\.5",
        ),
        ("[safety]\nmass_kg = '2'\n", r"safety\.mass_kg must be a number in 0\.05\.\.50 kg"),
        # out of range
        ("[mqtt]\nstatus_hz = 5.0\n", r"mqtt\.status_hz = 5\.0 is outside 1\.\.2 Hz"),
        ("[mqtt]\nmotor_hz = 20\n", r"mqtt\.motor_hz = 20 is outside 0\.1\.\.10 Hz"),
        ("[throttle]\nrate_hz = nan\n", r"throttle\.rate_hz = nan is outside 10\.\.1000 Hz"),
        ("[mavlink]\nsystem_id = 0\n", r"mavlink\.system_id = 0 is outside 1\.\.255"),
        ("[vehicle]\nmotor_order = [1, 2, 3, 13]\n", r"motor_order\[3\] = 13 is outside 1\.\.12"),
        ("[response]\nmin_height_m = -1\n", r"response\.min_height_m = -1 is outside 0\.\.500 m"),
        (
            "[safety]\ndrag_coefficient = 9.0\n",
            r"safety\.drag_coefficient = 9\.0 is outside 0\.1\.\.3$",
        ),
        # choices
        ("[throttle]\nsource = 'pwm'\n", r"throttle\.source must be one of auto, raw_command, mav"),
        ("[log]\nlevel = 'INFO'\n", r"log\.level must be one of debug, info, warning, error"),
        (
            "[vehicle]\nspin = ['cw', 'ccw', 'cw', 'left']\n",
            r"vehicle\.spin\[3\] must be one of cw",
        ),
        ("[response]\npolicy = 'panic'\n", r"response\.policy must be one of advisory, land, term"),
        # between fields
        (
            "[vehicle]\nn_motors = 6\n",
            r"vehicle\.motor_order has 4 entries, vehicle\.n_motors is 6",
        ),
        ("[vehicle]\nmotor_order = [1, 2, 2, 4]\n", r"motor_order = \[1, 2, 2, 4\] repeats"),
        ("[can]\nesc_to_motor = [0, 1, 2]\n", r"can\.esc_to_motor has 3 entries"),
        (
            "[can]\nesc_to_motor = [0, 1, 2, 4]\n",
            r"esc_to_motor = \[0, 1, 2, 4\] must name each motor",
        ),
        (
            "[throttle]\noutput_channels = [0, 1, 1, 3]\n",
            r"output_channels = \[0, 1, 1, 3\] repeats",
        ),
        (
            "[throttle]\noutput_min = 2000\noutput_max = 1000\n",
            r"output_max \(1000\) must be above",
        ),
        ("[recorder]\nrotate_mb = 100\nkeep_mb = 50\n", r"keep_mb \(50 MB\) must be at least"),
        ("[safety]\ndeploy_time_s = 0.05\n", r"unfold_time_s .* cannot exceed"),
        # strings with a meaning
        ("[vehicle]\nname = 'my drone'\n", r"vehicle\.name = 'my drone' must be 1\.\.64 letters"),
        ("[mqtt]\nvehicle_id = 'a/b'\n", r"mqtt\.vehicle_id = 'a/b' must be 1\.\.64 letters"),
        ("[can]\nbus = 'can0'\n", r"can\.bus: CAN bus 'can0': expected INTERFACE:CHANNEL"),
        ("[can]\nbus = 'socketcan:can0@1M'\n", r"can\.bus: .*no bit rate for socketcan"),
        ("[can]\nbus = 'slcan:/dev/ttyACM0@7M'\n", r"can\.bus: .*outside 10 kbit/s to 1 Mbit/s"),
        ("[mavlink]\nurl = 'udp://:14540'\n", r"mavlink\.url = 'udp://:14540': the scheme must be"),
        ("[mavlink]\nurl = 'udpin://127.0.0.1'\n", r"expected udpin://HOST:PORT"),
        ("[mavlink]\nurl = 'udpin://127.0.0.1:70000'\n", r"expected udpin://HOST:PORT"),
        ("[mavlink]\nurl = 'serial://'\n", r"expected serial://DEVICE\[:BAUD\]"),
        ("[mqtt]\nurl = 'tcp://127.0.0.1'\n", r"mqtt\.url = 'tcp://127\.0\.0\.1': the scheme must"),
        ("[mqtt]\nurl = 'mqtt://u:pw@host'\n", r"no credentials in the URL"),
        ("[mqtt]\nurl = 'mqtt://host:0'\n", r"the port must be 1\.\.65535"),
        ("[mqtt]\nurl = 'mqtt://host/topic'\n", r"nothing after it"),
        ("[mqtt]\nurl = 'mqtt://:1883'\n", r"no host"),
        ("[mqtt]\npassword_file = 'v.toml'\n", r"password_file needs mqtt\.username"),
        ("[mqtt]\ntls_ca = 'v.toml'\n", r"mqtt\.tls_ca is set but mqtt\.url is mqtt://"),
        (
            "[mqtt]\nurl = 'mqtts://host'\ntls_cert = 'v.toml'\n",
            r"tls_cert and mqtt\.tls_key go together",
        ),
        ("[vehicle\n", r"not valid TOML"),
    ],
)
def test_refused_naming_the_file_the_key_and_what_is_allowed(
    tmp_path: Path, body: str, match: str
) -> None:
    p = write(tmp_path, body)
    with pytest.raises(ConfigError, match=match) as info:
        load(p)
    assert str(info.value).startswith(f"{p}: ")


def test_missing_params_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"none\.toml: cannot read: No such file"):
        load(tmp_path / "none.toml")


def test_a_file_that_is_not_utf8_is_refused_not_a_traceback(tmp_path: Path) -> None:
    # TOML is UTF-8; tomllib raises UnicodeDecodeError (not TOMLDecodeError) on other bytes,
    # which both readers of the params file let through as a traceback before read_toml
    p = tmp_path / "latin1.toml"
    p.write_bytes(b"[vehicle]\nname = '\xe9'\n")
    with pytest.raises(ConfigError, match=r"latin1\.toml: not valid TOML: not UTF-8") as info:
        load(p)
    assert str(info.value).startswith(f"{p}: ")
    with pytest.raises(ConfigError, match=r"latin1\.toml: not valid TOML: not UTF-8"):
        cfg.load_airframe_safety(p)


@pytest.mark.parametrize(
    ("table", "key", "extra"),
    [
        ("mqtt", "password_file", "username = 'companion'\n"),
        ("mqtt", "tls_ca", "url = 'mqtts://broker.example'\n"),
        ("mqtt", "tls_key", "url = 'mqtts://broker.example'\ntls_cert = 'v.toml'\n"),
        ("model", "model", ""),
        ("model", "calibration", ""),
    ],
)
def test_files_that_must_exist(tmp_path: Path, table: str, key: str, extra: str) -> None:
    p = write(tmp_path, f"[{table}]\n{extra}{key} = 'secret/missing'\n")
    with pytest.raises(ConfigError, match=rf"{table}\.{key} = 'secret/missing': .* does not exist"):
        load(p)
    (tmp_path / "secret" / "missing").mkdir(parents=True)
    with pytest.raises(ConfigError, match=rf"{table}\.{key} = .* is not a file"):
        load(p)


# --- paths and computed defaults -----------------------------------------------------------


def test_relative_paths_resolve_against_the_file_not_the_working_directory(
    tmp_path: Path,
) -> None:
    conf = tmp_path / "etc" / "companion"
    (conf / "secret").mkdir(parents=True)
    (conf / "secret" / "pw").write_text("hunter2\n")
    (conf / "ca.pem").write_text("not checked here\n")
    shipped = REPO / "models" / "default"
    shutil.copy(shipped / "rnn-1x72.npz", conf / "m.npz")
    shutil.copy(shipped / "rnn-1x72.calibration.json", conf / "m.calibration.json")
    p = write(
        conf,
        "[model]\nmodel = 'm.npz'\n"
        "[mqtt]\nurl = 'mqtts://broker.example:8884'\ntls_ca = './ca.pem'\n"
        "username = 'companion'\npassword_file = 'secret/../secret/pw'\n"
        "[recorder]\ndirectory = '../../data/rec'\n",
    )
    s = load(p)
    assert s.model.model == conf / "m.npz"
    assert s.model.calibration is None
    assert s.mqtt.tls_ca == conf / "ca.pem"
    assert s.mqtt.password_file == conf / "secret" / "pw"
    assert s.recorder.directory == tmp_path / "data" / "rec"
    assert (s.mqtt.host, s.mqtt.port, s.mqtt.use_tls) == ("broker.example", 8884, True)
    # the calibration beside the model, and the model it was made for
    assert check_against_calibration(s) == (conf / "m.npz", conf / "m.calibration.json")


def test_state_directory_from_systemd(tmp_path: Path) -> None:
    env = {"STATE_DIRECTORY": f"{tmp_path}/state:{tmp_path}/other"}
    s = load(SHIPPED, environ=env)
    assert s.state_directory == tmp_path / "state"
    assert s.recorder.directory == tmp_path / "state" / "recordings"
    assert cfg.state_directory({"STATE_DIRECTORY": ""}) == tmp_path / "companion-state"


def test_vehicle_id_defaults_to_the_name_and_keys_keep_defaults(tmp_path: Path) -> None:
    s = load(write(tmp_path, "[vehicle]\nname = 'x500-b'\n[mqtt]\nurl = 'mqtt://[::1]'\n"))
    assert s.mqtt.vehicle_id == "x500-b"
    assert (s.mqtt.host, s.mqtt.port, s.mqtt.use_tls) == ("::1", 1883, False)
    assert s.can == cfg.CanSettings()
    s = load(write(tmp_path, "[mqtt]\nvehicle_id = 'fleet.7'\n"))
    assert s.mqtt.vehicle_id == "fleet.7"
    assert s.can.esc_map == {0: 0, 1: 1, 2: 2, 3: 3}


def test_a_hexacopter(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        "[vehicle]\nname = 'hexa'\nn_motors = 6\nmotor_order = [1, 2, 3, 4, 5, 6]\n"
        "spin = ['cw', 'ccw', 'cw', 'ccw', 'ccw', 'cw']\n"
        "[can]\nesc_to_motor = [5, 4, 3, 2, 1, 0]\n"
        "[throttle]\noutput_channels = [0, 1, 2, 3, 4, 5]\n",
    )
    s = load(p)
    assert s.can.esc_map[0] == 5
    # ... which the shipped quadrotor calibration cannot watch
    with pytest.raises(
        ConfigError, match=r"vehicle\.n_motors = 6, but the calibration .* is for 4"
    ):
        check_against_calibration(s)


# --- against the calibration ---------------------------------------------------------------


def test_a_calibration_of_another_model_is_refused(tmp_path: Path) -> None:
    cal = REPO / "models" / "default" / "rnn-1x72.calibration.json"
    p = write(
        tmp_path,
        f"[model]\nmodel = '{REPO / 'models' / 'fixtures' / 'random-rnn-1x72.npz'}'\n"
        f"calibration = '{cal}'\n",
    )
    with pytest.raises(ConfigError, match=r"\[model\]: .*was made for model .* recalibrate"):
        check_against_calibration(load(p))


def test_a_model_without_its_calibration_is_refused(tmp_path: Path) -> None:
    shutil.copy(REPO / "models" / "default" / "rnn-1x72.npz", tmp_path / "m.npz")
    p = write(tmp_path, "[model]\nmodel = 'm.npz'\n")
    with pytest.raises(ConfigError, match=r"m\.calibration\.json: no such calibration file"):
        check_against_calibration(load(p))


def test_lists_that_disagree_with_the_calibration_are_refused(tmp_path: Path) -> None:
    s = load(SHIPPED)
    bad = dataclasses.replace(s, can=dataclasses.replace(s.can, esc_to_motor=(0, 1, 2)))
    with pytest.raises(ConfigError, match=r"can\.esc_to_motor has 3 entries, the calibration"):
        check_against_calibration(bad)


@pytest.mark.parametrize(
    ("source", "refused"), [("mavlink", True), ("auto", True), ("raw_command", False)]
)
def test_an_output_rate_slower_than_the_setpoint_timeout(
    tmp_path: Path, source: str, refused: bool
) -> None:
    s = load(write(tmp_path, f"[throttle]\nsource = '{source}'\nrate_hz = 39.5\n"))
    if refused:
        with pytest.raises(ConfigError, match=r"rate_hz = 39.5 Hz is too slow .* at least 40 Hz"):
            check_against_calibration(s)
    else:
        check_against_calibration(s)
    fast_enough = dataclasses.replace(s, throttle=dataclasses.replace(s.throttle, rate_hz=40.0))
    check_against_calibration(fast_enough)


# --- the effective configuration -----------------------------------------------------------


def _reload(tmp_path: Path, s: cfg.Settings, env: dict[str, str]) -> cfg.Settings:
    text = cfg.effective_text(s)
    again = cfg.load_settings(write(tmp_path, text, "printed/effective.toml"), environ=env)
    return dataclasses.replace(again, path=s.path)


def test_effective_text_round_trips_the_shipped_file(tmp_path: Path) -> None:
    env = {"STATE_DIRECTORY": str(tmp_path / "state")}
    s = load(SHIPPED, environ=env)
    text = cfg.effective_text(s)
    assert f'directory = "{tmp_path / "state" / "recordings"}"' in text
    assert 'vehicle_id = "x500_v1"' in text
    assert _reload(tmp_path, s, env) == s


def test_effective_text_round_trips_every_value_changed(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text("x\n")
    (tmp_path / "ca.pem").write_text("x\n")
    body = (
        "[vehicle]\nname = 'q.b'\nmotor_order = [3, 1, 4, 2]\nspin = ['cw', 'cw', 'ccw', 'ccw']\n"
        "[can]\nbus = 'slcan:/dev/ttyACM0@500k'\nesc_to_motor = [3, 2, 1, 0]\n"
        "[throttle]\nsource = 'mavlink'\nauto_wait_s = 0.5\noutput_channels = [4, 5, 6, 7]\n"
        "output_min = 1000\noutput_max = 2000\nrate_hz = 250\n"
        "[mavlink]\nurl = 'serial:///dev/ttyAMA0:921600'\nsystem_id = 2\n"
        "parachute_component_id = 162\nstatustext = false\nreconnect_max_s = 1.5\n"
        "[mqtt]\nenabled = false\nurl = 'mqtts://gcs.example'\nvehicle_id = 'v-1'\n"
        "tls_ca = 'ca.pem'\nusername = \"u \\\\ \\u00e9 \\t\"\npassword_file = 'pw'\n"
        "status_hz = 1\nmotor_hz = 0.5\noutbox_size = 7\nkeepalive_s = 30\n"
        "[recorder]\nenabled = false\ndirectory = 'rec'\nrotate_mb = 1.25\nkeep_mb = 1e4\n"
        "[log]\nlevel = 'debug'\nformat = 'logfmt'\n"
        "[response]\npolicy = 'graded'\nmax_attempts = 3\ndry_run = true\n"
        "[safety]\nmass_kg = 2.25\ncanopy_area_m2 = 0\n"
    )
    s = load(write(tmp_path, body))
    assert s.mqtt.username == "u \\ \u00e9 \t"
    assert s.response.policy == "graded"
    assert s.safety.canopy_area_m2 == 0.0
    assert _reload(tmp_path, s, ENV) == s


# --- nothing but ConfigError, whatever the values ------------------------------------------

_TOML_VALUES = st.recursive(
    st.none()  # stands for "key absent"
    | st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5),
    max_leaves=8,
)
_KEYS = [(t.name, key) for t in table_docs() for key in t.fields]


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_any_value_loads_or_is_refused_cleanly(tmp_path: Path, data: st.DataObject) -> None:
    doc: dict[str, dict[str, Any]] = {}
    for table, key in data.draw(st.lists(st.sampled_from(_KEYS), min_size=1, max_size=4)):
        value = data.draw(_TOML_VALUES)
        if value is not None:  # nested Nones are written as "" (a string)
            doc.setdefault(table, {})[key] = value
    p = tmp_path / "fuzz.toml"
    p.write_text(_dump(doc))
    try:
        load(p)
    except ConfigError as exc:
        message = str(exc)
    else:
        return
    assert message.startswith(f"{p}: ")


def _dump(doc: dict[str, dict[str, Any]]) -> str:
    return "".join(
        f"[{t}]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in keys.items())
        for t, keys in doc.items()
    )


@pytest.mark.parametrize(
    ("body", "why"),
    [
        ('url = "udpin://127.0.0.1:14540"\nsource = "px4.local:5000"', "numeric IP:PORT"),
        ('url = "udpin://127.0.0.1:14540"\nsource = "127.0.0.1"', "numeric IP:PORT"),
        ('url = "serial:///dev/ttyAMA0:921600"\nsource = "127.0.0.1:5000"', "only a udpin"),
        ('url = "udpout://127.0.0.1:14580"\nsource = "127.0.0.1:5000"', "leave it out"),
    ],
)
def test_mavlink_source_is_checked(tmp_path: Path, body: str, why: str) -> None:
    """The pinned flight-controller address (issue 27, deliverable 3): an address the gate can
    compare a datagram's sender with, on a URL that has one."""
    with pytest.raises(ConfigError, match=why):
        load(write(tmp_path, f"[mavlink]\n{body}\n"))


def test_mavlink_source_pinned_loads(tmp_path: Path) -> None:
    s = load(write(tmp_path, '[mavlink]\nsource = "127.0.0.1:14580"\ncomponent_id = 0\n'))
    assert (s.mavlink.source, s.mavlink.component_id, s.mavlink.source_confirm_s) == (
        "127.0.0.1:14580",
        0,
        1.0,
    )
