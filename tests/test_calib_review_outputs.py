"""An ``--out`` file of ``calibrate`` / ``calibrate plan`` / ``calibrate run`` / ``hw identify`` that
fails to write once the work is done (a full disk: here a file-size limit set after the pre-run
check) comes after the report or ``--json``, as one error line naming the option and the file
(exit 2), and leaves no half-written file (an existing one replaced with ``--force`` stays as it was)."""
import json
import resource
import subprocess
import sys
import textwrap

import pytest

SIM = ["--controller", "sim", "--sensor", "sim-length", "--sensor", "sim-imu"]


def _limited(limit):
    """preexec_fn: every file the command writes may grow to ``limit`` bytes (SIGXFSZ is ignored by
    Python, so a longer write fails with EFBIG, "File too large", as on a full disk)."""
    def apply():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def _softctl(args, cwd, limit=None):
    return subprocess.run([sys.executable, "-m", "softctl.cli.main", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd, preexec_fn=_limited(limit) if limit else None)


def _err_lines(stderr):
    return [ln for ln in stderr.splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A calibration run on the simulated rig (seeded): its log, and the report of fitting it."""
    d = tmp_path_factory.mktemp("calib")
    r = _softctl(["calibrate", "run", "extensa", *SIM, "--log", "cal.csv", "--out", "ref.toml"], d)
    assert r.returncode == 0, r.stderr
    return d


def test_calibrate_fit_out_that_fails_to_write_comes_after_the_json_and_leaves_no_file(logged):
    r = _softctl(["calibrate", "extensa", "cal-1.csv", "--correction", "--out", "arm.toml", "--json"], logged,
                 limit=600)
    assert r.returncode == 2, r.stderr
    d = json.loads(r.stdout)
    assert d["accepted"] is True and d["written"] is None and d["validation"]["passed"] is True
    msg = ("--out arm.toml: could not be written (File too large); the calibration ran and its report is "
           "above")
    assert d["write_error"] == msg
    assert _err_lines(r.stderr) == [f"softctl: error: {msg}"]
    assert sorted(p.name for p in logged.iterdir()) == ["cal-1.csv", "ref.toml"]


def test_calibrate_fit_text_report_survives_and_a_forced_file_stays_whole(logged, tmp_path):
    old = tmp_path / "arm.toml"
    old.write_text((logged / "ref.toml").read_text())
    before = old.read_bytes()
    r = _softctl(["calibrate", "extensa", str(logged / "cal-1.csv"), "--correction", "--out", str(old), "--force"],
                 tmp_path, limit=600)
    assert r.returncode == 2, r.stderr
    assert "validation on 332 held-out samples" in r.stdout and "residual RMS length" in r.stdout
    assert "written to" not in r.stdout
    assert _err_lines(r.stderr) == [f"softctl: error: --out {old}: could not be written (File too large); the "
                                    "calibration ran and its report is above"]
    assert old.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["arm.toml"]


def test_calibrate_plan_out_that_fails_to_write_comes_after_the_summary(tmp_path, tmp_path_factory):
    elsewhere = tmp_path_factory.mktemp("plan")
    ref = _softctl(["calibrate", "plan", "extensa", "--out", "plan.csv", "--json"], elsewhere)
    assert ref.returncode == 0, ref.stderr
    r = _softctl(["calibrate", "plan", "extensa", "--out", "plan.csv", "--json"], tmp_path, limit=1000)
    assert r.returncode == 2, r.stderr
    s = json.loads(r.stdout)
    assert s["written"] is None and s["rows"] > 100
    drop = ("written", "write_error")
    assert {k: v for k, v in s.items() if k not in drop} == \
        {k: v for k, v in json.loads(ref.stdout).items() if k not in drop}
    assert _err_lines(r.stderr) == ["softctl: error: --out plan.csv: could not be written (File too large); the "
                                    "plan's summary is above"]
    assert list(tmp_path.iterdir()) == []
    t = _softctl(["calibrate", "plan", "extensa", "--out", "plan.csv"], tmp_path, limit=1000)
    assert t.returncode == 2 and t.stdout.startswith("plan: 20 s in 1 segment(s)")
    assert "plan written" not in t.stdout and len(_err_lines(t.stderr)) == 1
    assert list(tmp_path.iterdir()) == []


def test_calibrate_run_out_that_fails_after_the_run_keeps_the_json_and_the_logs(logged, tmp_path):
    # the rig runs and the logs are written in full; only then does the disk "fill up" (the limit
    # is set when calibration_run returns, after the pre-run check of --out and the logs)
    script = textwrap.dedent("""
        import resource, sys
        import softctl.calibration.run as run

        inner = run.calibration_run

        def then_full(*a, **k):
            done = inner(*a, **k)
            resource.setrlimit(resource.RLIMIT_FSIZE, (600, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
            return done

        run.calibration_run = then_full
        from softctl.cli.main import main
        main(sys.argv[1:])
    """)
    r = subprocess.run([sys.executable, "-c", script, "calibrate", "run", "extensa", *SIM, "--log", "cal.csv",
                        "--out", "arm.toml", "--json"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    d = json.loads(r.stdout)
    assert d["logs"] == ["cal-1.csv"]
    with open(tmp_path / "cal-1.csv") as f:
        assert d["segments"][0]["steps"] == sum(1 for _ in f) - 1 > 500        # every step's row, no fault row
    assert d["accepted"] is True and d["written"] is None
    assert _err_lines(r.stderr) == ["softctl: error: --out arm.toml: could not be written (File too large); the "
                                    "calibration ran and its report is above"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal-1.csv"]
    # the log is the same run as the fixture's (seeded rig and plan): nothing of it was lost
    ref = _softctl(["calibrate", "extensa", "cal-1.csv", "--correction", "--json"], logged)
    assert json.loads(ref.stdout)["rms_after"] == d["rms_after"]


IDENTIFY = ["hw", "identify", "extensa", "--opt", "channels=8", "--opt", "wiring=3,4,1,2,6,5", "--sensor",
            "sim-imu"]


def test_hw_identify_out_that_fails_to_write_comes_after_the_report(tmp_path):
    ref = _softctl([*IDENTIFY, "--json"], tmp_path)            # the same seeded bench, nothing written
    assert ref.returncode == 0, ref.stderr
    r = _softctl([*IDENTIFY, "--out", "bench.toml", "--json"], tmp_path, limit=100)
    assert r.returncode == 2, r.stderr
    d = json.loads(r.stdout)
    msg = ("--out bench.toml: could not be written (File too large); the channels were identified and the "
           "report is above")
    assert d["channel_map"]["channel_map"] == [3, 4, 1, 2, 6, 5] and d["written"] is None
    assert d["write_error"] == msg
    assert {k: v for k, v in d.items() if k != "write_error"} == \
        {k: v for k, v in json.loads(ref.stdout).items() if k != "write_error"}
    assert _err_lines(r.stderr) == [f"softctl: error: {msg}"]
    assert list(tmp_path.iterdir()) == []
    # text, over an existing parameter file with --force: the table printed, the file as it was
    old = tmp_path / "arm.toml"
    old.write_text("[params]\nstiffness = 1900.0\n")
    t = _softctl([*IDENTIFY, "--out", str(old), "--force"], tmp_path, limit=100)
    assert t.returncode == 2
    assert "channel map: bellows 1..6 -> driver channels 3,4,1,2,6,5 of 8" in t.stdout
    assert "as an option: --opt channel_map=3,4,1,2,6,5" in t.stdout
    assert _err_lines(t.stderr) == [f"softctl: error: --out {old}: could not be written (File too large); the "
                                    "channels were identified and the report is above"]
    assert old.read_text() == "[params]\nstiffness = 1900.0\n"
    assert [p.name for p in tmp_path.iterdir()] == ["arm.toml"]
