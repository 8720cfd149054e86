"""The command line: its checks, made before Hydra creates a run directory, and the app.

:func:`main` is ``python train_sim.py`` and the ``rnnctl`` command alike: :func:`precheck` with
the arguments first, then the Hydra app (:func:`task`: config -> run). Every override is composed
into the config and validated (types, ranges, unknown keys and group options), so that a
mistake prints one line naming the key and the fix (``did you mean rnn.beta?``), exits 2, and
leaves no directory behind. Hydra's own syntax (``+key``, ``~key``, ``hydra/launcher=...``,
``-m``, ``--cfg``) is left to Hydra; sweep overrides (``rnn.beta=0.2,0.5``) are checked element
by element, and a sweep without ``-m`` gets one line instead of Hydra's "Ambiguous value".
Where the check itself cannot judge an argument it stays silent and Hydra decides.
"""
from __future__ import annotations

import difflib
import re
import shutil
import sys
from pathlib import Path

from .config import ConfigError, config_keys, default_config_dir, register_configs, to_app_config

CONFIG_DIR = default_config_dir()
CONFIG_PATH = "pkg://rnnctl.configs"  # the same folder, as Hydra names a package's configs
# Flags after which rnnctl does not second-guess Hydra (help, other configs, shell completion).
HANDS_OFF = {"--help", "-h", "--hydra-help", "--version", "--info", "-i", "--shell-completion", "-sc",
             "--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd", "--experimental-rerun"}
TAKES_VALUE = {"--cfg", "-c", "--package", "-p"}
TYPE_WORDS = {"Integer": "an integer", "Float": "a number", "Boolean": "true or false", "String": "a string"}
MAX_SWEEP_CHECKS = 32


def overrides_of(argv: list[str]) -> list[str] | None:
    """The override arguments of a train_sim.py command line; None where rnnctl stays out."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        flag = a.split("=", 1)[0]
        if flag in HANDS_OFF:
            return None
        if flag in TAKES_VALUE:
            skip = "=" not in a
            continue
        if a.startswith("-"):
            continue  # -m, --multirun, --run, --resolve
        out.append(a)
    return out


def suggest(word: str, candidates) -> str:
    """' (did you mean X?)' for the closest candidate, or ''."""
    best = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {best[0]}?)" if best else ""


def _group_options(group: str) -> list[str]:
    d = CONFIG_DIR / group
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def _groups() -> list[str]:
    return sorted(p.name for p in CONFIG_DIR.iterdir() if p.is_dir() and p.name != "hydra" and p.name[0] not in "_.")


def sibling_keys(key: str, cfg) -> list[str]:
    """The keys beside ``key`` (dotted, list items as .N): those of its parent node in cfg, and for
    an entry of faults.items, every parameter of that fault's type. [] where there is no such node."""
    from omegaconf import DictConfig, OmegaConf

    from ..sim.faults import FAULT_TYPES

    parent = re.sub(r"\[(\d+)\]", r".\1", key).rsplit(".", 1)[0] if "." in key or "[" in key else ""
    node = OmegaConf.select(cfg, parent) if parent and cfg is not None else None
    if not isinstance(node, DictConfig):
        return []
    names = set(node.keys())
    cls = FAULT_TYPES.get(node.get("type")) if re.fullmatch(r"faults\.items\.\d+", parent) else None
    if cls is not None:
        names |= {f for f in cls.__dataclass_fields__ if f != "kind"}
    return [f"{parent}.{k}" for k in sorted(names)]


def one_line(err: Exception, override: str, keys: list[str], cfg=None) -> str:
    """A composition error of Hydra or OmegaConf as one line that names the key and the fix.
    cfg: the config composed without this override (for the keys beside an unknown one)."""
    msg, cause = str(err), err.__cause__
    cmsg = str(cause) if cause is not None else ""
    full_key = (re.search(r"full_key: (\S+)", cmsg) or re.search(r"override '([^']+)'", msg))
    key = full_key.group(1) if full_key else override.split("=", 1)[0].lstrip("+~")
    value = override.split("=", 1)[1] if "=" in override else ""
    m = re.search(r"Could not find '([^'/]+)/([^']+)'", msg)
    if m:  # an unknown option of a config group
        group, opt = m.groups()
        options = _group_options(group)
        return (f"{group}={opt}: no such {group} option{suggest(opt, options)}; choose from {', '.join(options)}")
    if "not in" in cmsg or "No match in config" in msg or "Could not override" in msg:
        dotted = re.sub(r"\[(\d+)\]", r".\1", key)
        near = suggest(dotted, sibling_keys(key, cfg)) or suggest(key, keys + _groups())
        return f"{override}: {key} is not a config key{near}; python train_sim.py --help lists them"
    m = re.search(r"could not be converted to (\w+)", cmsg)
    if m:
        want = TYPE_WORDS.get(m.group(1), m.group(1).lower())
        return f"{override}: {key} takes {want}, got {value!r}"
    if "is not a valid bool" in cmsg:
        return f"{override}: {key} takes true or false, got {value!r}"
    if "is not a ListConfig" in cmsg:
        return f"{override}: {key} takes a list, e.g. {key}=[a,b], got {value!r}"
    if "does not support deletion" in cmsg:
        return f"{override}: {key} cannot be deleted; set it to another value instead"
    first = (cmsg or msg).strip().splitlines()[0] if (cmsg or msg).strip() else type(err).__name__
    return f"{override}: {first}"


def _checks(overrides: list[str]) -> list[tuple[str, list[str]]]:
    """(the override shown in a message, the overrides to compose) for each check to make."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    prefix = {"ADD": "+", "FORCE_ADD": "++", "DEL": "~"}
    base, sweeps = [], []
    for o in parsed:
        if o.key_or_group.startswith("hydra"):
            continue
        if o.is_sweep_override():
            head = prefix.get(o.type.name, "") + o.key_or_group
            sweeps.append([f"{head}={v}" for v in list(o.sweep_string_iterator())[:MAX_SWEEP_CHECKS]])
        else:
            base.append(o.input_line)
    firsts = [s[0] for s in sweeps]
    out = [(" ".join(base + firsts) or "(defaults)", base + firsts)]
    for i, s in enumerate(sweeps):  # each further element with the others at their first
        for v in s[1:]:
            out.append((v, base + firsts[:i] + [v] + firsts[i + 1:]))
    return out


def precheck(argv: list[str]) -> str | None:
    """None if the command line composes into a valid config, else the one-line reason."""
    overrides = overrides_of(argv)
    if overrides is None or not (CONFIG_DIR / "config.yaml").is_file():
        return None
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException, OverrideParseException
    from omegaconf.errors import OmegaConfBaseException

    try:
        checks = _checks(overrides)
    except OverrideParseException as err:
        return f"could not parse the overrides: {str(err).strip().splitlines()[0]}"
    multirun = any(a in ("-m", "--multirun") or a.startswith("hydra.mode=MULTIRUN") for a in argv)
    if not multirun and len(checks) > 1:  # a sweep (a,b,c) without -m: Hydra's four-line "Ambiguous value"
        first = next((o for o in overrides if not o.startswith("hydra") and "=" in o and
                      ("," in o.split("=", 1)[1] or "range(" in o or "choice(" in o)), None)
        if first is None:
            return "a sweep override needs -m (one job per value)"
        key, vals = first.split("=", 1)
        batch = {"rnn.beta": "sweep.beta", "faults.items.1.onset": "sweep.onset"}.get(key)
        return (f"{first} is a sweep: add -m to run one job per value" +
                (f", or use {batch}=[{vals}] to run them all in one batch" if batch else "") +
                f", or quote it ({key}='{vals}') if you mean the text")
    register_configs()
    keys: list[str] = []
    try:
        for shown, ovs in checks:
            GlobalHydra.instance().clear()
            with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
                if not keys:
                    keys = config_keys(compose("config"))
                try:
                    cfg = compose("config", overrides=ovs)
                except (HydraException, OmegaConfBaseException) as err:
                    bad = _culprit(err, ovs)
                    try:
                        rest = compose("config", overrides=[o for o in ovs if o != bad])
                    except (HydraException, OmegaConfBaseException):
                        rest = None
                    return one_line(err, bad, keys, rest)
            try:
                to_app_config(cfg)
            except ConfigError as err:
                return str(err) if shown == "(defaults)" or len(checks) == 1 else f"{shown}: {err}"
    finally:
        GlobalHydra.instance().clear()
    return None


def _culprit(err: Exception, ovs: list[str]) -> str:
    """The override an error is about (the one its message or full_key names)."""
    text = f"{err} {err.__cause__ or ''}"
    for o in ovs:
        key = o.split("=", 1)[0].lstrip("+~")
        if o in text or f"'{key}'" in text or f"full_key: {key}" in text or f"'{key.split('.')[0]}/" in text:
            return o
    return ovs[-1] if ovs else ""


def remove_if_clutter(run_dir: str | Path, since: float) -> None:
    """Delete a run directory that holds nothing but what Hydra made for this refused run
    (``.hydra/`` and log files written after ``since``), so a refused run leaves nothing. A
    directory another run writes in (its claim file, its outputs, their temporary names, which
    come and go while this looks) is left as it is."""
    d = Path(run_dir)
    if not d.is_dir():
        return
    entries = list(d.iterdir())
    if not all(p.name == ".hydra" or p.suffix == ".log" for p in entries):
        return
    try:
        made_now = all(p.stat().st_mtime >= since - 1 for p in entries)
    except FileNotFoundError:  # an entry went between listing and reading: another run writes here
        return
    if made_now:
        shutil.rmtree(d, ignore_errors=True)
        # and the outputs/<date>/ folder of the default layout, if that is now empty
        up = d.parent
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", up.name) and up.is_dir() and not any(up.iterdir()):
            up.rmdir()


def fail(msg: str) -> None:
    print(f"rnnctl: configuration error: {msg}", file=sys.stderr)
    sys.exit(2)


def task(cfg) -> float:
    """The Hydra task of ``python train_sim.py`` and the ``rnnctl`` command: config -> run ->
    the median MSE of the PD+RNN rollouts (diverged: inf), the number a sweeper optimizes."""
    import time

    from hydra.core.hydra_config import HydraConfig

    from ..sim.threads import concurrent_jobs_of
    from .app import run

    started = time.time()
    hc = HydraConfig.get()
    # Under multirun, each job's table is headed by its number and overrides.
    job = f"#{hc.job.num}: {' '.join(hc.overrides.task) or '(defaults)'}" if hc.mode.name == "MULTIRUN" else None
    try:
        app_cfg = to_app_config(cfg)
        summary = run(app_cfg, hc.runtime.output_dir, job=job, concurrent_jobs=concurrent_jobs_of(hc),
                      overrides=list(hc.overrides.task))
    except ConfigError as err:  # found only once built (a trajectory file, a checkpoint, ...)
        remove_if_clutter(hc.runtime.output_dir, started)
        fail(str(err))
    return summary["objective"]


def main(config_path: str = CONFIG_PATH) -> None:
    """The command line: check the arguments before Hydra makes a run directory, then run the
    Hydra app on them (``rnnctl ...`` is ``python train_sim.py ...``)."""
    import hydra

    register_configs()
    problem = precheck(sys.argv[1:])
    if problem:
        fail(problem)
    hydra.main(version_base="1.3", config_path=config_path, config_name="config")(task)()

