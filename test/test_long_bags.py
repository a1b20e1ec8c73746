"""The bag tools read a bag as it streams by, in memory that does not grow with it: on bags
of a few seconds, what they give read in small windows is exactly what they give with the
whole run in memory, and what they hold stays the same when the bag is twice as long. (The
long bags themselves, minutes of them, are ``kecbf bench --long``'s.)"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kecbf_ros.contract import GROUND_TRUTH_FIELDS, STATUS_FIELDS, labelled_row


def _bag(folder: Path, seconds: float, *args) -> Path:
    subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "run", "--scenario", "step",
                    "--transport", "inprocess", "--duration", str(seconds), "--no-plots",
                    "--out", str(folder), *args], check=True, stdout=subprocess.DEVNULL)
    return folder / "step.mcap"


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """Two runs of the step in process: 2.5 s and 5 s."""
    root = tmp_path_factory.mktemp("long_bags")
    return {"short": _bag(root / "short", 2.5), "long": _bag(root / "long", 5.0)}


def test_the_fast_chunk_reader_gives_the_mcap_librarys_order(bags):
    """BagReader.messages without the library's heap: the same messages in the same order
    as mcap's log_time_order reader, all topics and a subset."""
    from mcap.reader import make_reader

    from kecbf_ros.bags.bagfile import BagReader

    for topics in (None, ["kecbf/status", "franka/joint_states"]):
        ours = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data)
                for m in BagReader(bags["short"]).messages(topics)]
        with open(bags["short"], "rb") as f:
            theirs = [(c.topic, m.log_time, m.publish_time, m.data)
                      for _, c, m in make_reader(f).iter_messages(topics=topics,
                                                                  log_time_order=True)]
        assert ours == theirs and len(ours) > 1000


def test_the_batch_decoders_give_what_one_message_at_a_time_gives(bags):
    """JointStates, labelled arrays and wrenches decoded a window at a time (cdr_batch) equal
    each message decoded alone, and a message of another layout in a run is read alone."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.bags.cdr_batch import read_joint_states, read_labelled_arrays
    from kecbf_ros.ros.cdr import JointStateReader, LabelledArrayReader

    reader = BagReader(bags["short"])
    states = [m.data for m in reader.messages(["franka/joint_states"])]
    states.insert(5, states[0][:4] + states[0][4:])  # equal bytes: still the batch
    stamps, position, velocity, _ = read_joint_states(states)
    one = JointStateReader()
    for i, cdr in enumerate(states):
        js = one.read(cdr)
        assert stamps[i] == js.stamp_ns
        np.testing.assert_array_equal(position[i], js.position)
        np.testing.assert_array_equal(velocity[i], js.velocity)
    status = [m.data for m in reader.messages(["kecbf/status"])]
    rows = read_labelled_arrays(status)
    for block, cdr in zip(rows, status, strict=True):
        np.testing.assert_array_equal(block, LabelledArrayReader().rows(cdr))


def _split(run, rows: int):
    """A RunData as windows of ``rows`` rows of each kind, the kinds interleaved as a bag
    holds them (a status a little after its ground truth)."""
    from kecbf_ros.offline.windows import Window

    whole = run.window()
    n = max(len(whole.truth), len(whole.status), 1)
    for start in range(0, n, rows):
        part = slice(start, start + rows)
        yield Window(joint=whole.joint[part], nominal=whole.nominal[part],
                     command=whole.command[part], status=whole.status[part],
                     truth=whole.truth[part], truth_wall=whole.truth_wall[part],
                     wrench=whole.wrench[part],
                     truth_rows_per_message=whole.truth_rows_per_message,
                     sim_diagnostics=whole.sim_diagnostics if start + rows >= n else None,
                     parameter_changes=whole.parameter_changes if start == 0 else [])


def test_the_streamed_summary_is_the_whole_runs_to_the_last_digit(bags):
    """summary.json's figures reduced in windows of 50, 777 and the default messages equal
    those of the whole run in memory (one window), key by key, digit by digit, with the
    steady window's averages too."""
    from kecbf_ros.offline.analysis import load_run, summarize
    from kecbf_ros.offline.run_summary import summarize_bag

    run = load_run(bags["short"])
    for steady in (None, 0.7):
        loaded = json.dumps(summarize(run, 1.0, steady_window=steady))
        for messages in (50, 777, None):
            streamed = summarize_bag(bags["short"], 1.0, steady_window=steady,
                                     messages=messages)
            assert json.dumps(streamed) == loaded, (steady, messages)


def test_the_limit_in_force_is_resolved_across_windows():
    """K_max tuned live (0.4 J from the status stamped 0.0105 s on), a status arriving a
    row after its ground truth: the excess, the time above and the changes, reduced in
    windows of 1 to 7 rows, are those of the whole run; a status that goes back in time
    is counted."""
    from kecbf_ros.offline.analysis import RunData
    from kecbf_ros.offline.run_summary import RunSummary

    t = np.arange(40) * 1e-3
    energy = 0.3 + 0.01 * np.arange(40)
    truth = np.zeros((40, len(GROUND_TRUTH_FIELDS)))
    truth[:, GROUND_TRUTH_FIELDS.index("stamp_s")] = t
    truth[:, GROUND_TRUTH_FIELDS.index("kinetic_energy")] = energy
    limits = np.where(t >= 0.0105, 0.4, 1.0)
    status = np.array([labelled_row(STATUS_FIELDS, {
        **dict.fromkeys(STATUS_FIELDS, 0.0), "stamp_s": s, "k_max": k,
        "active": float(i % 3 == 0), "safety_power": -0.01 * i, "nominal_age": 0.0})
        for i, (s, k) in enumerate(zip(t, limits, strict=True))])
    run = RunData(truth=truth, status=np.roll(status, 1, axis=0), truth_wall_t=t)
    run.status[0] = status[0]  # each status a row after its truth, the first in place

    def reduced(rows):
        summary = RunSummary(1.0)
        for window in _split(run, rows):
            summary.add(window)
        return summary.result()

    whole = reduced(1000)
    assert whole["k_max_changes"] == 1 and whole["min_k_max_in_force"] == 0.4
    assert whole["max_energy_excess"] == pytest.approx(energy[-1] - 0.4)
    for rows in range(1, 8):
        assert json.dumps(reduced(rows)) == json.dumps(whole), rows
    late = RunSummary(1.0)
    late.add(run.window())
    late.add(next(_split(RunData(truth=truth[:1], status=status[:1],
                                 truth_wall_t=t[:1]), 1)))
    assert late.result()["statuses_out_of_order"] >= 1


def _held_at_most(summary, bag, messages) -> int:
    """The most rows ``summary`` held while reducing ``bag`` in windows of ``messages``."""
    from kecbf_ros.offline.windows import iter_windows

    most = 0
    for window in iter_windows(bag, messages=messages):
        summary.add(window)
        most = max(most, summary.held())
    summary.result()
    return most


def test_what_the_summary_holds_does_not_grow_with_the_bag(bags):
    """The rows the summary keeps while it reads (its waiting ground truths, the steady
    window's, the first publish times) are the same for a bag twice as long."""
    from kecbf_ros.offline.run_summary import RunSummary

    held = {name: _held_at_most(RunSummary(1.0, steady_window=0.5), bag, 500)
            for name, bag in bags.items()}
    assert 0 < held["long"] <= held["short"] * 1.1 + 10, held


def test_what_refilter_holds_does_not_grow_with_the_bag(bags, monkeypatch, tmp_path):
    """refilter keeps a horizon of inputs (1 s of stamps here) and the commands of the
    last LAG_NS of log time (here shortened to 0.5 s, under both bags' lengths): the most
    it holds is the same for a bag twice as long, and the replay is exact."""
    from kecbf_ros.offline import replay_inputs
    from kecbf_ros.offline.refilter import refilter

    monkeypatch.setattr(replay_inputs, "LAG_NS", 500_000_000)
    monkeypatch.setattr(replay_inputs.RecordedInputs.__init__, "__defaults__",
                        (500_000_000,))
    most = {"now": 0}
    ready = replay_inputs.RecordedInputs.ready

    def counted(self, final=False):
        most["now"] = max(most["now"], self.held())
        yield from ready(self, final)

    monkeypatch.setattr(replay_inputs.RecordedInputs, "ready", counted)
    held = {}
    for name, bag in bags.items():
        most["now"] = 0
        replay = refilter(bag, tmp_path / f"{name}.mcap", plot=False)
        assert replay["max_abs_diff_to_recorded_Nm"] == 0.0
        held[name] = most["now"]
    assert 0 < held["long"] <= held["short"] * 1.1, held


def test_the_report_figures_keep_their_points_and_every_peak():
    """An envelope keeps BUCKETS bins however long the series, and the drawn line holds its
    true extremes: a one-sample spike in an hour at 1 kHz shows at full height."""
    from kecbf_ros.offline.envelope import BUCKETS, Decimated, Envelope

    envelope, kept = Envelope(), Decimated(1, points=500)
    for hour_block in range(36):  # an hour of a 1 kHz series, 100 s at a time
        t = hour_block * 100.0 + np.arange(100_000) * 1e-3
        values = np.sin(t)
        if hour_block == 20:
            values[12_345] = 7.0  # one spike
        envelope.add(t, values)
        kept.add(t, values[:, None])
    line_t, line = envelope.line()
    assert len(line) <= 2 * BUCKETS and line.max() == 7.0 and line.min() >= -1.0
    assert line_t.max() <= 3600.0 and envelope.count.sum() == 3_600_000
    assert len(kept.t) <= 500 and np.all(np.diff(kept.t) > 0)


def test_the_report_read_in_windows_draws_what_the_whole_run_gives(bags, tmp_path):
    """The report's status counts and envelopes reduced window by window equal those of the
    whole run as one window; the report writes its four figures and the counts."""
    from kecbf_ros.offline.analysis import load_run
    from kecbf_ros.offline.plots import RunFigures, figures_of
    from kecbf_ros.offline.report import StatusCounts, report, status_counts
    from kecbf_ros.offline.run_summary import reduce_bag

    streamed, counts = RunFigures(), StatusCounts()
    reduce_bag(bags["short"], [streamed, counts], messages=300)
    whole = figures_of(load_run(bags["short"]))
    for name in ("energy", "estimate", "k_max", "power", "external", "nominal", "command"):
        a, b = getattr(streamed, name), getattr(whole, name)
        np.testing.assert_array_equal(a.line(), b.line(), err_msg=name)
    np.testing.assert_array_equal(streamed.q.values, whole.q.values)
    assert counts.by_name() == status_counts(load_run(bags["short"]))
    paths = report(bags["short"], tmp_path / "report")
    assert sorted(p.name for p in paths) == ["ee_trajectory.png", "kinetic_energy.png",
                                            "power.png", "status_counts.json", "torques.png"]
    assert json.loads((tmp_path / "report" / "status_counts.json").read_text()) == \
        counts.by_name()


def test_a_bag_cut_mid_chunk_is_read_up_to_its_last_whole_chunk(bags, tmp_path):
    """A recording cut off mid-chunk (its writer killed): the streamed summary reads it up
    to its last whole chunk and the reader says where it stopped; kecbf recover's closed
    copy holds the same messages and gives the same summary."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.bags.recovery import recover
    from kecbf_ros.offline.run_summary import RunSummary, reduce_bag, summarize_bag

    data = bags["short"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    reader = BagReader(cut)
    summary = RunSummary(1.0, metadata=reader.metadata())
    reduce_bag(reader, [summary])
    assert reader.cut and "was cut off" in reader.cut and "kecbf recover" in reader.cut
    streamed = summary.result()
    assert 0 < streamed["steps"] < 2501
    saved = recover(cut, tmp_path / "saved.mcap")
    assert saved.messages == sum(1 for _ in BagReader(cut).messages())
    recovered = summarize_bag(tmp_path / "saved.mcap", 1.0)
    assert {k: recovered[k] for k in ("steps", "max_kinetic_energy", "commands")} == \
        {k: streamed[k] for k in ("steps", "max_kinetic_energy", "commands")}


def test_bench_long_measures_every_tool_on_two_lengths(tmp_path):
    """``kecbf bench --long`` on two short bags (its default lengths are 60 and 300 s): each
    tool's time, speed and peak memory at each length, the streamed summary equal to the
    loaded one and the replay exact; the targets judged (not asserted: they are timings)."""
    out = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "bench", "--long", "1",
                          "2", "--out", str(tmp_path)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads((tmp_path / "long" / "long.json").read_text())
    assert report["lengths_s"] == [1.0, 2.0]
    for length in ("1s", "2s"):
        row = report["tools"][length]
        for tool in ("summary", "report", "refilter", "render", "recover"):
            assert row[tool]["wall_s"] > 0 and 50 < row[tool]["peak_rss_mb"] < 2000, tool
        assert row["checks"]["summary_equal_to_loaded"]
        assert row["checks"]["refilter_max_abs_diff_Nm"] == 0.0
    assert all(isinstance(v, bool) for v in report["targets"].values())
    table = (tmp_path / "long" / "long.md").read_text()
    assert all(f"| {tool} |" in table for tool in ("summary", "report", "refilter"))
    bad = subprocess.run([sys.executable, "-m", "kecbf_ros.cli", "bench", "--long", "5"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "two or more lengths" in bad.stderr


def test_refilter_waits_for_an_input_logged_after_later_statuses(bags, tmp_path):
    """A starved controller: its nominal of one state reaches the recorder 50 ms late,
    after the filter's statuses of the next states. The streamed replay still pairs that
    command with it and gives every command back (seen in a realtime run beside two busy
    loops, where a first version replayed the command as braking only: 2.7 Nm off)."""
    from kecbf_ros.bags.bagfile import BagReader, BagWriter
    from kecbf_ros.offline.refilter import refilter

    reader = BagReader(bags["short"])
    messages = list(reader.messages())
    nominals = [i for i, m in enumerate(messages) if m.topic == "kecbf/nominal_torque"]
    late = messages[nominals[len(nominals) // 2]]
    late.log_time_ns += 50_000_000
    messages.sort(key=lambda m: m.log_time_ns)  # stable: the rest as recorded
    moved = tmp_path / "late.mcap"
    with BagWriter(moved) as writer:
        for topic, type_name in reader.topics().items():
            writer.add_topic(topic, type_name)
        for m in messages:
            writer.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
        for name, values in reader.metadata().items():
            writer.add_raw_metadata(name, values)
    replay = refilter(moved, tmp_path / "replay.mcap", plot=False)
    assert replay["max_abs_diff_to_recorded_Nm"] == 0.0
    assert replay["commands"] == refilter(bags["short"], tmp_path / "r.mcap",
                                          plot=False)["commands"]
