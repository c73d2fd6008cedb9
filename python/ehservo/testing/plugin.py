"""The pytest plugin of ehservo (registered by the ``pytest11`` entry point ``ehservo``): fixtures for closed-loop
runs, options, markers, artifacts on failure and baselines.

Fixtures
  ehservo_run(scenario, controller=None, overrides=None)   a simulated run (ehservo.simulate, GIL released)
  ehservo_rig(rig=None, duration_s=2.0, faults=(), ...)     the C++ node and the simulated devices on an
                                                            in-process virtual bus, in simulated time
  ehservo_vcan(rig=None, duration_s=..., faults=())         ehservo-rt and `ehservo rig` over SocketCAN in the
                                                            QEMU VM (skipped with the reason where it cannot run)
  ehservo_baseline                                          metrics and traces against stored baselines
  ehservo_plant                                             a plant of a Monte Carlo set (marker ehservo_plants)
Options
  --ehservo-artifacts DIR   where failing tests leave their artifacts (default: pytest's basetemp/ehservo-artifacts)
  --ehservo-require-vcan    a test that needs the VM fails, rather than skips, where the VM cannot run
  --ehservo-rebaseline      rewrite the baselines the tests compare against
Markers
  ehservo_vcan              the test runs over SocketCAN in the VM (deselect with -m "not ehservo_vcan")
  slow                      the test takes long (deselect with -m "not slow")
  ehservo_plants(scenario, count=10, seed=1, vary=None, margin=0.1)   parametrise ehservo_plant over a Monte
                            Carlo set's plants, one test per plant, identified "seed<S>-plant<i>"
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import pytest

from ehservo.testing import assessments
from ehservo.testing.runs import ClosedLoopRun, file_name

_STATE = pytest.StashKey["_TestState"]()


@dataclass
class _TestState:
    runs: list
    verdicts: list
    artifacts_root: Path


@dataclass(frozen=True)
class MonteCarloPlant:
    """Plant `index` of the Monte Carlo set of `seed` on `scenario`: its drawn values as scenario overrides."""
    scenario: str
    seed: int
    index: int
    overrides: Mapping[str, Any]

    def __str__(self) -> str:
        return f"seed{self.seed}-plant{self.index}"


def pytest_addoption(parser):
    group = parser.getgroup("ehservo", "ehservo closed-loop tests")
    group.addoption("--ehservo-artifacts", metavar="DIR", default=None,
                    help="where a failing test leaves its trace, figures, CAN log and scenario, one folder per "
                         "test (default: pytest's basetemp/ehservo-artifacts)")
    group.addoption("--ehservo-require-vcan", action="store_true", default=False,
                    help="fail, rather than skip, a test that needs the vcan VM where the VM cannot run")
    group.addoption("--ehservo-rebaseline", action="store_true", default=False,
                    help="rewrite the baselines the tests compare against (ehservo_baseline)")


_ARTIFACTS = pytest.StashKey[Optional[Path]]()
_BASELINES_WRITTEN = pytest.StashKey[set]()
_ARTIFACTS_WRITTEN = pytest.StashKey[list]()  # (test id, what was written or why not), for the terminal summary


def pytest_configure(config):
    given = config.getoption("--ehservo-artifacts")
    # resolved once, against where pytest was started: a test that changes directory does not move it
    config.stash[_ARTIFACTS] = (Path(config.invocation_params.dir) / given).resolve() if given else None
    config.stash[_BASELINES_WRITTEN] = set()
    config.stash[_ARTIFACTS_WRITTEN] = []
    config.addinivalue_line("markers", "ehservo_vcan: runs ehservo-rt and the simulated rig over SocketCAN in the "
                                       "QEMU VM (ehservo_vcan fixture)")
    config.addinivalue_line("markers", "slow: takes long; deselect with -m 'not slow'")
    config.addinivalue_line("markers", "ehservo_plants(scenario, count=10, seed=1, vary=None, margin=0.1): "
                                       "parametrise the ehservo_plant fixture over plants of a Monte Carlo set")


def pytest_generate_tests(metafunc):
    if "ehservo_plant" not in metafunc.fixturenames:
        return
    marker = metafunc.definition.get_closest_marker("ehservo_plants")
    if marker is None:
        return  # the fixture fails this test alone, saying what it needs
    try:
        plants = monte_carlo_plants(*marker.args, **marker.kwargs)
    except Exception as exc:  # noqa: BLE001 - a bad marker fails its own test, not the whole collection
        plants = [_InvalidMarker(f"{metafunc.definition.nodeid}: @pytest.mark.ehservo_plants: {exc}")]
    metafunc.parametrize("ehservo_plant", plants, ids=str, indirect=True)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
    # A test that uses ehservo_vcan is an ehservo_vcan test, marked or not: -m "not ehservo_vcan" leaves it out.
    for item in items:
        if "ehservo_vcan" in getattr(item, "fixturenames", ()) and item.get_closest_marker("ehservo_vcan") is None:
            item.add_marker(pytest.mark.ehservo_vcan)


@dataclass(frozen=True)
class _InvalidMarker:
    message: str

    def __str__(self) -> str:
        return "invalid-ehservo_plants"


def monte_carlo_plants(scenario, count: int = 10, seed: int = 1, vary: Optional[Sequence[str]] = None,
                       margin: float = 0.1) -> list[MonteCarloPlant]:
    """Plants 0 … count−1 of the Monte Carlo set of `seed` on `scenario` (a case number or a file), drawn as
    ``ehservo montecarlo`` draws them (ehservo.robustness.plants): the same scenario, vary, margin, seed and
    index, the same plant. `vary`: names, or one string of comma-separated names as ``--vary`` takes them."""
    if isinstance(vary, str):
        vary = [v.strip() for v in vary.split(",") if v.strip()]
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"count = {count!r}: must be an integer >= 1")
    from ehservo.robustness.plants import DEFAULT_VARY, PlantSet, check_plant_set
    from ehservo.scenarios import case_path
    path = case_path(scenario) if isinstance(scenario, int) else Path(scenario)
    plants = PlantSet.of_scenario(path, {}, vary=tuple(vary or DEFAULT_VARY), margin=margin, seed=seed)
    check_plant_set(plants)
    d = plants.base().to_dict()
    return [MonteCarloPlant(str(path), seed, i, plants.draws(i, d)) for i in range(count)]


@pytest.fixture
def ehservo_plant(request) -> MonteCarloPlant:
    """A plant of the Monte Carlo set named by the test's ehservo_plants marker; pass ``overrides=
    ehservo_plant.overrides`` to ehservo_run."""
    if not hasattr(request, "param"):
        pytest.fail(f"{request.node.nodeid}: the ehservo_plant fixture needs "
                    "@pytest.mark.ehservo_plants(scenario, count=..., seed=...)", pytrace=False)
    if isinstance(request.param, _InvalidMarker):
        pytest.fail(request.param.message, pytrace=False)
    return request.param


@pytest.fixture(autouse=True)
def _ehservo_record(request, tmp_path_factory):
    """Collects the test's runs and verdicts, for its artifacts should it fail."""
    root = request.config.stash[_ARTIFACTS] or tmp_path_factory.getbasetemp() / "ehservo-artifacts"
    state = _TestState(runs=[], verdicts=[], artifacts_root=root)
    try:  # a folder an earlier session left for this test goes: what is there is this session's
        from ehservo.testing.artifacts import remove_stale
        remove_stale(_artifacts_folder(root, request.node))
    except OSError:
        pass  # not ours, or not removable: the failure's own write reports it
    request.node.stash[_STATE] = state
    previous = assessments._recorder
    assessments._recorder = state.verdicts
    yield state
    assessments._recorder = previous


def _register(request, run: ClosedLoopRun) -> ClosedLoopRun:
    request.node.stash[_STATE].runs.append(run)
    for key, value in run.metrics.items():
        if isinstance(value, (int, float, str, bool)) or value is None:
            request.node.user_properties.append((f"{run.label}: {key}", value))
    return run


@pytest.fixture
def ehservo_run(request):
    """A factory: ``ehservo_run(scenario, controller=None, overrides=None, label=None)`` simulates one controller
    of a scenario (a case number 1-3 or a scenario file; default controller: the file's first) with every
    sample kept, and returns the run (ehservo.testing.ClosedLoopRun): its signals, ``metrics`` and the scenario
    as run."""
    import ehservo
    from ehservo.testing.runs import from_simulation

    def run(scenario, controller: Optional[str] = None, overrides: Optional[Mapping[str, Any]] = None,
            label: Optional[str] = None) -> ClosedLoopRun:
        config = ehservo.load_case(scenario, overrides)
        keys = list(config.controller_keys)
        name = controller or keys[0]
        if name not in keys:
            raise ValueError(f"{config.source}: no controller {name!r}; it has {', '.join(keys)}")
        result = ehservo.simulate(config, name, trace=True, trace_every=1)
        return _register(request, from_simulation(config, name, result, label or ""))

    return run


def _rig_file(rig) -> Path:
    from ehservo.scenarios import config_root
    return Path(rig) if rig is not None else config_root() / "rig" / "rig.toml"


@pytest.fixture
def ehservo_rig(request, tmp_path):
    """A factory: ``ehservo_rig(rig=None, duration_s=2.0, faults=(), scenario_overrides=None, **options)`` runs the
    controller node of ehservo-rt against the simulated devices of `ehservo rig` on an in-process virtual bus, lock
    step with SYNC, in simulated time (deterministic). `rig`: a rig file (default: the shipped rig.toml);
    `faults`: the rig's fault specs (``ehservo rig --fault``, e.g. ``"freeze:position_sensor@0.5"``); further
    options as ``ehservo.can_loop.run_in_process`` takes them (resets, stop_s, restarts, excitation, ...). The
    bus log (.asc) is kept with the run."""
    from ehservo import _core
    from ehservo.can_loop import run_in_process
    from ehservo.testing.runs import from_rig, rig_scenario_text
    count = [0]

    def run(rig=None, duration_s: float = 2.0, faults: Sequence = (),
            scenario_overrides: Optional[Mapping[str, Any]] = None, label: Optional[str] = None,
            **options) -> ClosedLoopRun:
        from ehservo.scenarios import toml_literal
        path = _rig_file(rig)
        overrides = [(k, toml_literal(v)) for k, v in (scenario_overrides or {}).items()]
        count[0] += 1
        log = tmp_path / f"rig_{count[0]}.asc"
        result = run_in_process(path, duration_s, faults=faults, log=log, scenario_overrides=overrides, **options)
        config = _core.load_rig(str(path), overrides)
        return _register(request, from_rig(path, result, log, rig_scenario_text(path, config), label or ""))

    return run


@pytest.fixture(scope="session")
def _ehservo_vcan_ready(request):
    """None where a vcan run can go ahead (the host has vcan0, or the VM is prepared), else why not. A test
    session installs and fetches nothing: preparing the VM is the user's step (the reason says how)."""
    from ehservo import vcan_vm
    if vcan_vm.host_has_vcan():
        return None
    reason = vcan_vm.not_ready()
    return None if reason is None else f"the vcan VM cannot run here: {reason}"


@pytest.fixture
def ehservo_vcan(request, tmp_path, _ehservo_vcan_ready):
    """A factory: ``ehservo_vcan(rig=None, duration_s=3.0, faults=())`` runs ehservo-rt and ``ehservo rig`` as
    separate processes over SocketCAN (vcan0): on this host if it has vcan, else in the QEMU VM of
    ehservo.vcan_vm. Skips with the reason where neither can run (``--ehservo-require-vcan``: fails). `rig`:
    default the shipped rig.toml where the host has vcan, rig_vm.toml (25 Hz) in the emulated VM."""
    if _ehservo_vcan_ready is not None:
        if request.config.getoption("--ehservo-require-vcan"):
            pytest.fail(f"--ehservo-require-vcan: {_ehservo_vcan_ready}", pytrace=False)
        pytest.skip(_ehservo_vcan_ready)
    from ehservo.testing import vcan
    count = [0]

    def run(rig=None, duration_s: float = 3.0, faults: Sequence[str] = (), label: Optional[str] = None):
        count[0] += 1
        out = tmp_path / f"vcan_{count[0]}"
        return _register(request, vcan.run(rig, duration_s, faults, out, label=label or ""))

    return run


@pytest.fixture
def ehservo_baseline(request):
    """Compares a run's metrics or signals with the baseline stored beside the test file (``baselines/<module>/
    <test>``), within absolute and relative tolerances; ``--ehservo-rebaseline`` rewrites it."""
    from ehservo.testing.baselines import Baseline
    directory = Path(request.node.path).parent / "baselines" / Path(request.node.path).stem
    return Baseline(directory, file_name(request.node.name), rewrite=request.config.getoption("--ehservo-rebaseline"),
                    written=request.config.stash[_BASELINES_WRITTEN])


def _artifacts_folder(root: Path, item) -> Path:
    return root / file_name(item.nodeid)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    state = item.stash.get(_STATE, None)
    if state is None or report.when != "call" or not report.failed or not (state.runs or state.verdicts):
        return
    from ehservo.testing.artifacts import write_artifacts
    directory = _artifacts_folder(state.artifacts_root, item)
    try:
        figures = write_artifacts(directory, state.runs, state.verdicts)
    except Exception as exc:  # noqa: BLE001 - the test's own failure stays the report; the rest of the run goes on
        said = f"could not be written to {directory}: {exc}"
        report.sections.append(("ehservo artifacts", said))
        item.config.stash[_ARTIFACTS_WRITTEN].append((item.nodeid, said))
        return
    report.sections.append(("ehservo artifacts", f"{directory}"))
    item.config.stash[_ARTIFACTS_WRITTEN].append((item.nodeid, str(directory)))
    if item.config.pluginmanager.hasplugin("html"):
        from pytest_html import extras
        report.extras = getattr(report, "extras", []) + [extras.url(directory.as_uri(), name="ehservo artifacts")] + [
            extras.png(base64.b64encode(f.read_bytes()).decode("ascii"), name=f.name) for f in figures]


def pytest_terminal_summary(terminalreporter, config):
    # Also here, not only in the failure's report sections, which --tb=no and --show-capture=no leave out.
    written = config.stash.get(_ARTIFACTS_WRITTEN, [])
    if written:
        terminalreporter.write_sep("-", "ehservo artifacts of the failing tests")
        for nodeid, where in written:
            terminalreporter.write_line(f"{nodeid}: {where}")
