"""The run skeleton (granmpi.dynamics.runs) and the observable protocol (granmpi.observables).

References written here: a toy run whose state is a counter (its checkpoints,
its stops and its resumes are checked against the tick arithmetic of the
cadence), and a toy observable registered with real md and exact runs, whose
cadence is checked against the multiples of its interval, whose values
against an independent numpy reduction of the velocities (the kinetic
energy, which the built-in Energy observable also reports), and whose
checkpoint against an uninterrupted run (bitwise).
"""

import os
import shutil
import signal
import time

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.errors import InputError
from granmpi.exact import ExactConfig, run_exact
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig, run_md
from granmpi.observables import OBSERVABLES, BlockAverage, Observable
from granmpi.dynamics.runs import Estimate, Run, Signals, datasets, read_data

from conftest import assert_same_run, copy_shared, stored_packing
from loglines import LogLines

COMM = MPI.COMM_WORLD
LOG = get_logger(COMM)


# ------------------------------------------------------------------ the skeleton

class _Counter(Run):
    """A run whose tick adds the tick number to a sum; checkpoints kept in memory."""

    LABEL, TICKS = "toy", "ticks"
    CHECK_EVERY = 3
    store = {}

    def __init__(self, total, resume=False, signal_at=None):
        self.comm, self.logger, self.ckpt = COMM, LOG, "(memory)"
        self.total, self.resume, self.signal_at = total, resume, signal_at
        self.checkpoints, self.destroyed = [], False

    def prepare(self):
        self.done, self.sum, self.wall = 0, 0, 0.0
        if self.resume:
            self.done, self.sum, self.wall = self.store["state"]

    def advance(self):
        self.done += 1
        self.sum += self.done
        if self.done == self.signal_at and COMM.Get_rank() == 0:
            os.kill(os.getpid(), signal.SIGUSR1)  # one rank only: the vote spreads it

    def position(self):
        return self.done

    def write_checkpoint(self, wall):
        self.checkpoints.append(self.done)
        self.store["state"] = (self.done, self.sum, wall)

    def results(self):
        return dict(sum=self.sum, done=self.done)

    def destroy(self):
        self.destroyed = True


def test_loop_runs_to_the_end_and_checkpoints_on_its_cadence():
    run = _Counter(10)
    assert run.drive(checkpoint_every=1e9, stop_at=None) == dict(sum=55, done=10)
    assert run.checkpoints == [] and run.destroyed
    # a checkpoint due at every vote: every CHECK_EVERY ticks, but not at the end
    run = _Counter(10)
    assert run.drive(checkpoint_every=-1.0, stop_at=None) == dict(sum=55, done=10)
    assert run.checkpoints == [3, 6, 9]


def test_stop_at_checkpoints_and_resume_continues():
    run = _Counter(20)
    assert run.drive(checkpoint_every=1e9, stop_at=8) is None  # stop_at votes off-cadence
    assert run.checkpoints == [8] and run.destroyed
    again = _Counter(20, resume=True)
    assert again.drive(checkpoint_every=1e9, stop_at=None) == dict(sum=210, done=20)


def test_a_signal_on_one_rank_stops_every_rank_at_the_next_vote():
    old = signal.getsignal(signal.SIGUSR1)
    run = _Counter(20, signal_at=4)
    with LogLines(LOG) as lines:
        assert run.drive(checkpoint_every=1e9, stop_at=None) is None
    assert run.checkpoints == [6]  # the vote after tick 4 is at tick 6, on every rank
    assert signal.getsignal(signal.SIGUSR1) is old  # the handlers are restored
    if COMM.Get_rank() == 0:
        assert any("stopped by SIGUSR1 after 6 of 20 ticks" in m for m in lines.lines)
    again = _Counter(20, resume=True)
    assert again.drive(checkpoint_every=1e9, stop_at=None) == dict(sum=210, done=20)


def test_signals_are_remembered_not_fatal():
    with Signals() as s:
        os.kill(os.getpid(), signal.SIGTERM)
        assert s.caught == "SIGTERM"


def test_an_error_in_the_loop_still_destroys():
    class Broken(_Counter):
        def advance(self):
            raise RuntimeError("boom")

    run = Broken(5)
    with pytest.raises(RuntimeError, match="boom"):
        run.drive(1e9, None)
    assert run.destroyed


def test_the_loop_logs_an_estimate_from_its_work_count():
    run = _Counter(50)
    with LogLines(LOG) as lines:
        run.drive(1e9, None)
    if COMM.Get_rank() == 0:
        found = [m for m in lines.lines if m.startswith("toy: 50 ticks, one took")]
        assert len(found) == 1, lines.lines
    est = Estimate(COMM, None, "x", "units")
    est.start()
    time.sleep(0.01)
    assert est.first_done(99) >= 0.99 and est.seconds < 99 * 5.0
    # several units timed at once: their mean; an upper bound says so
    est = Estimate(COMM, LOG, "y", "units", note="the limit", bound=True)
    with LogLines(LOG) as lines:
        est.start()
        time.sleep(0.05)
        assert 0.0999 <= est.first_done(10, 12, timed=5) < 0.45  # 10 x 0.05 s / 5 (not / 1)
    if COMM.Get_rank() == 0:
        assert lines.lines[0].startswith("y: 12 units (the limit), one took ")
        assert " s: at most " in lines.lines[0] and "long stage" not in lines.lines[0]


def test_datasets_and_read_data(tmp_path):
    path = tmp_path / f"d{COMM.Get_rank()}.h5"
    with h5py.File(path, "w") as f:
        f["a/b/c"] = np.arange(3)
        f["a/d"] = 2.5
        f["e"] = np.ones(2)
    with h5py.File(path, "r") as f:
        assert sorted(datasets(f)) == ["a/b/c", "a/d", "e"]
        got = read_data(f, "a/")
    assert set(got) == {"a/b/c", "a/d"} and np.array_equal(got["a/b/c"], np.arange(3))


# ------------------------------------------------------------------ the protocol

class KineticSum(Observable):
    """Toy: the kinetic energy per particle from a plain numpy sum, and the ticks seen."""

    name = "toy_kinetic"
    ROWS = {"toy_speed2_sum": "particles"}

    def __init__(self, setup):
        self.comm, self.every = setup.comm, 2 * setup.every[0]
        self.n, self.mass = setup.packing.n, setup.packing.attrs["mass"]
        self.ticks = []
        self.speed2_sum = np.zeros(len(setup.packing.positions))
        self.blocks = {"toy_kinetic": BlockAverage(())}

    def sample(self, now):
        v = np.asarray(now.va).reshape(-1, 3)
        total = self.comm.allreduce(float((v * v).sum()))
        self.blocks["toy_kinetic"].add(np.array(0.5 * self.mass * total / self.n))
        self.speed2_sum += (v * v).sum(axis=1)
        self.ticks.append(now.tick)

    def state(self):
        data, rows = super().state()
        data["toy_ticks"] = np.array(self.ticks, dtype=np.int64)
        rows["toy_speed2_sum"] = self.speed2_sum
        return data, rows

    def restore(self, data, rows):
        super().restore(data, rows)
        self.ticks = [int(t) for t in data["toy_ticks"]]
        self.speed2_sum = np.array(rows["toy_speed2_sum"], dtype=np.float64)

    def result(self):
        r = self.blocks["toy_kinetic"].result()
        return (dict(toy_ticks=np.array(self.ticks, dtype=np.int64)),
                dict(toy_kinetic=float(r["mean"])),
                dict(toy_speed2=(self.speed2_sum / max(len(self.ticks), 1), self.n)))


@pytest.fixture(scope="module")
def base(module_tmp):
    return stored_packing(module_tmp, "base.h5", 40, 2)


def _results(path, group):
    with h5py.File(path, "r") as f:
        g = f[group]
        return {k: g[k][()] for k in g}, dict(g.attrs)


def test_a_toy_observable_is_sampled_checkpointed_and_written_by_md(base, module_tmp):
    cfg = MDConfig(model="normal", steps=600, equil=100, sample_every=5, sv_every=50,
                   psi_every=50, q_max=4.0)
    whole = copy_shared(base[0], module_tmp, "toy-whole.h5")
    out = run_md(COMM, whole, cfg, LOG, extra_observables=[KineticSum])
    data, attrs = _results(whole, "results/normal/md")
    # sampled on its own cadence (every 10 production steps), and only then
    assert np.array_equal(data["toy_ticks"], np.arange(10, 601, 10))
    # it saw the same velocities as the built-in energy observable (a 5-step cadence
    # of the same trajectory: the means agree to the noise of half the samples)
    assert abs(attrs["toy_kinetic"] - attrs["kinetic_energy_per_particle"]) < \
        4 * attrs["kinetic_energy_per_particle_err"]
    assert data["toy_speed2"].shape == (40,) and np.all(data["toy_speed2"] > 0)
    assert out["attrs"]["toy_kinetic"] == attrs["toy_kinetic"]
    # interrupted mid-way: the checkpoint holds its state; resumed, it ends bitwise equal
    parts = copy_shared(base[0], module_tmp, "toy-parts.h5")
    assert run_md(COMM, parts, cfg, LOG, stop_at=400, extra_observables=[KineticSum]) is None
    ckpt = os.path.splitext(parts)[0] + ".normal-md.ckpt.h5"
    with h5py.File(ckpt, "r") as f:
        g = f["checkpoint"]
        assert np.array_equal(g["observers/toy_ticks"][()], np.arange(10, 301, 10))
        assert g["observers/toy_kinetic/count"][()] == 30 and g["toy_speed2_sum"].shape == (40,)
        # the built-in observers keep the layout of docs/schema.md
        assert {"u", "v", "f_r", "ever_opened", "psi_sum"} <= set(g)
        assert {"max_ratio_seen", "kinetic_energy", "energy", "sv", "psi_mean",
                "psi_hist"} <= set(g["observers"])
    run_md(COMM, parts, cfg, LOG, resume=True, extra_observables=[KineticSum])
    again, again_attrs = _results(parts, "results/normal/md")
    assert set(again) == set(data)
    for key in data:
        assert np.array_equal(data[key], again[key], equal_nan=True), key
    assert again_attrs["toy_kinetic"] == attrs["toy_kinetic"]


def test_a_checkpoint_of_the_layout_before_classes_resumes_bitwise(base, module_tmp):
    """Checkpoints written before observables were classes held the contact counts as
    ``observers/counts`` = (checks, Psi samples, open contacts); they still resume."""
    cfg = MDConfig(model="normal", steps=600, equil=100, sample_every=5, sv_every=50,
                   psi_every=25, q_max=4.0)
    whole = copy_shared(base[0], module_tmp, "legacy-whole.h5")
    ref = run_md(COMM, whole, cfg, LOG)
    parts = copy_shared(base[0], module_tmp, "legacy-parts.h5")
    assert run_md(COMM, parts, cfg, LOG, stop_at=437) is None
    if COMM.Get_rank() == 0:
        with h5py.File(os.path.splitext(parts)[0] + ".normal-md.ckpt.h5", "r+") as f:
            g = f["checkpoint/observers"]
            checks, opened = g["contact_counts"][()]
            psi = g["psi_mean/count"][()]
            del g["contact_counts"]
            g["counts"] = np.array([checks, psi, opened], dtype=np.int64)
            assert checks == (437 - 100) // 5 and psi == (437 - 100) // 25
    COMM.Barrier()
    out = run_md(COMM, parts, cfg, LOG, resume=True)
    assert_same_run(ref, out, ("n_samples", "n_psi_samples", "contacts_open_fraction_mean",
                               "contacts_opened_fraction", "psi_mean",
                               "kinetic_energy_per_particle"))


def test_resume_without_a_checkpointed_observable_is_refused(base, module_tmp):
    cfg = MDConfig(model="normal", steps=300, equil=10, sample_every=5, observe=("energy",))
    path = copy_shared(base[0], module_tmp, "toy-missing.h5")
    assert run_md(COMM, path, cfg, LOG, stop_at=100) is None
    with pytest.raises(InputError, match="toy_kinetic"):
        run_md(COMM, path, cfg, LOG, resume=True, extra_observables=[KineticSum])


def test_a_toy_observable_in_exact_sampling(base, module_tmp):
    path = copy_shared(base[0], module_tmp, "toy-exact.h5")
    cfg = ExactConfig(model="stokes", samples=40, observe=("energy",), eta_s=0.5)
    run_exact(COMM, path, cfg, LOG, extra_observables=[KineticSum])
    data, attrs = _results(path, "results/stokes/exact")
    assert np.array_equal(data["toy_ticks"], np.arange(2, 41, 2))
    # Stokes drag: equipartition, 3 B / (2 eta_s) per particle, from independent samples
    expected = 3 * cfg.B / (2 * cfg.eta_s)
    assert abs(attrs["toy_kinetic"] / expected - 1) < 0.25


def test_a_checkpoint_key_written_twice_is_refused(base, module_tmp):
    class Twice(KineticSum):
        name = "twice"

    cfg = MDConfig(model="normal", steps=300, equil=10, sample_every=5, observe=("energy",))
    path = copy_shared(base[0], module_tmp, "toy-twice.h5")
    with pytest.raises(InputError, match="toy_ticks"):
        run_md(COMM, path, cfg, LOG, stop_at=100, extra_observables=[KineticSum, Twice])


@pytest.mark.invariance
def test_exact_sampling_with_an_extra_observable_on_any_rank_count(base, module_tmp):
    """The samples are keyed by global indices: the same results on every rank count
    (to the rounding of the Allreduce sums)."""
    cfg = ExactConfig(model="normal", samples=12, q_max=4.0, eta_n=0.5)
    path = copy_shared(base[0], module_tmp, "ranks-exact.h5")
    run_exact(COMM, path, cfg, LOG, extra_observables=[KineticSum])
    world = _results(path, "results/normal/exact")
    alone = os.path.join(module_tmp, f"alone-exact-{COMM.Get_rank()}.h5")
    shutil.copyfile(base[0], alone)
    run_exact(MPI.COMM_SELF, alone, cfg, LOG, extra_observables=[KineticSum])
    serial = _results(alone, "results/normal/exact")
    assert set(world[0]) == set(serial[0])
    for key, value in world[0].items():
        assert np.allclose(value, serial[0][key], rtol=1e-8, atol=1e-14, equal_nan=True), key
    for key in ("toy_kinetic", "kinetic_energy_per_particle", "psi_mean"):
        assert np.isclose(world[1][key], serial[1][key], rtol=1e-8), key


def test_observable_names_are_unique_and_builtin_order_is_kept(base, module_tmp):
    class Clash(KineticSum):
        name = "energy"

    path = copy_shared(base[0], module_tmp, "toy-clash.h5")
    with pytest.raises(InputError, match="name of its own"):
        run_md(COMM, path, MDConfig(model="normal", steps=10, equil=0, observe=("energy",)),
               LOG, extra_observables=[Clash])
    assert OBSERVABLES == ("modes", "energy", "sv", "psi")
