"""The verifier dataset: a `train.collect` folder -> featurized episodes -> labelled windows.

    eps = read_collection("data/verifier/object")          # validates manifest and shards
    data = make_splits(eps, WindowConfig())                # episode-disjoint 60/20/20
    data.train.windows.index   # (M, 8) rows of data.train.table, one window per sample

Samples are `corrector.gate.SAMPLE_EVERY` (2) env steps apart (`labels/t`). Sample i of an episode
is the end of the window of samples i - 7 .. i; the first samples of an episode repeat sample 0 in
front (edge padding), which is also what the online verifier sees at an episode's start.

Risk labels, two rules (`WindowConfig.labels`):

`"onset"` (observable failures): a failure's onset is the sample at which the teacher fires a
failure event (`labels/failure[i]` != 0: the event happened in env steps (t_i - 2, t_i]): the
first moment the failure shows in the scene (the target is displaced from the hand's course, the
jaws closed on nothing, the object left the hand, it rests off the goal, the goal moved away).
Positives run from the onset until recovery, the teacher's alarm: the first later sample whose
stage is past the previous sample's (forward progress: the reach re-aligned, the re-grasp lifted,
...), or SUCCESS, else to the episode's end. TIMEOUT events fire on a timer with no observable
onset and start no positives. Every other sample is 0, including the samples before an exogenous
shift: nothing observable precedes it. Nothing is excluded.

`"horizon"` (the paper's): with d the distance t_j - t_i >= 0 from sample i to the nearest event
at or after it (an event recorded at sample i itself counts, d = 0), TIMEOUT included:

    1   if d <= horizon (10 env steps: this sample and the next 5)
    0   if d > exclusion (20 env steps) or there is no later event
    -1  excluded (10 < d <= 20): neither, left out of the risk loss and the metrics

Episodes split three ways (`WindowConfig.split_by`): `"episode"` a seeded permutation of
episodes; `"seed"` of perturbation seeds, so every episode of one seed lands in one part
(collections whose tasks share seeds share their schedules); `"task"` holds out whole tasks for
test (`test_tasks`, or two drawn with the seed) and splits the other tasks' seeds into train and
validation.

Stage target: `labels/stage` at sample i where it is APPROACH .. PLACE, else -1 (no stage loss).

Each row of a table is one sample's 123 inputs in `corrector.verifier.FIELDS` order: agent-view
features (54), wrist features (54), state (8), executed action (7). Features are computed once,
while reading, with `corrector.features.featurize`.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from corrector.gate import SAMPLE_EVERY  # env steps between samples (checked against each manifest)
from corrector.stages import NUM_PREDICTED

FEATURIZE_CHUNK = 64  # frames per featurizer call; one fixed shape, so it compiles once
STD_FLOOR = 1e-3  # normalisation std floor: a constant input (e.g. a colour that never changes) has std 0


class DatasetError(ValueError):
    """A collection that cannot be read as it is; the message names the file and what to do."""


LABEL_RULES = ("horizon", "onset")
SPLITS = ("episode", "seed", "task")
HELD_OUT_TASKS = 2  # tasks held out for test by split_by="task" when test_tasks is not given


@dataclasses.dataclass(frozen=True)
class WindowConfig:
    window: int = 8  # samples per window (16 env steps)
    labels: str = "horizon"  # risk label rule, LABEL_RULES (module docstring)
    horizon: int = 10  # env steps ("horizon" labels): a failure this close ahead -> label 1
    exclusion: int = 20  # env steps ("horizon" labels): a failure farther than this (or none) -> 0; between: excluded
    split: tuple[float, float, float] = (0.6, 0.2, 0.2)  # train / val / test fractions (of episodes or seeds)
    split_by: str = "episode"  # SPLITS: what the split permutes
    test_tasks: tuple[int, ...] = ()  # split_by="task": the held-out tasks (empty: HELD_OUT_TASKS drawn)
    seed: int = 0  # the permutation of the split

    def __post_init__(self):
        if self.window < 1 or self.horizon < 0 or self.exclusion < self.horizon:
            raise ValueError(
                f"need window >= 1 and 0 <= horizon <= exclusion; got window={self.window}, "
                f"horizon={self.horizon}, exclusion={self.exclusion}"
            )
        if self.labels not in LABEL_RULES:
            raise ValueError(f"unknown label rule {self.labels!r}; choose one of {', '.join(LABEL_RULES)}")
        if self.split_by not in SPLITS:
            raise ValueError(f"unknown split {self.split_by!r}; choose one of {', '.join(SPLITS)}")
        if len(self.split) != 3 or min(self.split) <= 0 or abs(sum(self.split) - 1) > 1e-6:
            raise ValueError(f"split={self.split}: need three positive fractions summing to 1")


@dataclasses.dataclass
class Episode:
    key: str  # "<shard file>/demo_<i>"
    task: int
    episode: int
    condition: str
    config: str  # "no_assist" or "rule_prompt"
    success: bool
    inputs: np.ndarray  # (T, 123) float32: agent features, wrist features, state, action
    stage: np.ndarray  # (T,) int8 corrector.stages.Stage
    failure: np.ndarray  # (T,) int8 corrector.teacher.Failure (0: none)
    t: np.ndarray  # (T,) int32 env step of each sample
    seed: int = -1  # the perturbation seed it ran (-1: not recorded)
    perturbation: dict = dataclasses.field(default_factory=dict)  # `perturb.Events.record` of the episode

    def onsets(self) -> np.ndarray:
        """Env steps of its observable failure onsets: teacher events other than TIMEOUT."""
        from corrector.teacher import observable_events

        return self.t[observable_events(self.failure)].astype(np.int64)


# ---- reading -----------------------------------------------------------------------------------


def read_manifest(folder: str) -> dict:
    """manifest.json of a collection, checked for the fields this reader relies on."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(
            f"no collection folder {folder!r}: collect one with "
            f"`python -m train.collect --out {folder}` or pass --data to an existing one"
        )
    path = os.path.join(folder, "manifest.json")
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{path} does not exist: {folder!r} is not a train.collect folder "
            "(or the collection never finished a shard); run train.collect into it"
        )
    try:
        with open(path) as f:
            man = json.load(f)
        shards = man["shards"]
        every = man.get("args", {}).get("sample_every", SAMPLE_EVERY)
    except (OSError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise DatasetError(
            f"{path}: not a train.collect manifest ({type(e).__name__}: {e}); recollect or restore the file"
        ) from e
    if not shards:
        raise DatasetError(
            f"{path} lists no finished shards: the collection is empty; run train.collect "
            "with the same arguments to fill it"
        )
    if every != SAMPLE_EVERY:
        raise DatasetError(
            f"{path}: samples every {every} env steps, but the verifier's windows assume "
            f"{SAMPLE_EVERY}; recollect with this version of train.collect"
        )
    return man


def read_collection(folder: str, progress: bool = False) -> list[Episode]:
    """All episodes of a collection, featurized, in manifest order. Raises `DatasetError` naming
    the shard for missing, unreadable or truncated shards and for disagreements with the manifest."""
    man = read_manifest(folder)
    items = list(man["shards"].items())
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="reading shards", unit="shard")
    out = []
    for name, entry in items:
        out.extend(_read_shard(os.path.join(folder, name), entry))
    return out


def _read_shard(path: str, entry: dict) -> list[Episode]:
    import h5py

    redo = (
        "delete it and its entry in manifest.json, then rerun train.collect with the same arguments to redo that shard"
    )
    if not os.path.exists(path):
        raise DatasetError(f"{path} is listed in manifest.json but missing; {redo}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file, corrupt or truncated ({e}); {redo}") from e
    try:
        with f:
            data = f["data"]
            want = [f"demo_{e}" for e in entry["episodes"]]
            have = sorted(data, key=lambda s: int(s.split("_")[1]))
            if sorted(want) != sorted(have):
                raise DatasetError(f"{path} holds episodes {have} but manifest.json lists {want}; {redo}")
            counts = entry.get("samples", [None] * len(want))
            return [_read_demo(path, data, d, n, int(data.attrs["task"])) for d, n in zip(want, counts)]
    except (OSError, KeyError, ValueError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{path}: unreadable or incomplete ({type(e).__name__}: {e}); {redo}") from e


def _read_demo(path: str, data, demo: str, expected: int | None, task: int) -> Episode:
    from corrector.verifier import FIELDS

    g = data[demo]
    arrays = {
        "agent": g["obs/agentview_rgb"][:],
        "wrist": g["obs/eye_in_hand_rgb"][:],
        "state": g["obs/state"][:],
        "action": g["actions"][:],
        "stage": g["labels/stage"][:],
        "failure": g["labels/failure"][:],
        "t": g["labels/t"][:],
    }
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1 or (expected is not None and lengths["t"] != expected):
        raise DatasetError(
            f"{path}/{demo}: arrays of unequal length {lengths} (manifest: {expected} samples); "
            "the shard is inconsistent: delete it and its manifest entry and recollect it"
        )
    for k, shape in (
        ("agent", (112, 112, 3)),
        ("wrist", (112, 112, 3)),
        ("state", (FIELDS["state"],)),
        ("action", (FIELDS["action"],)),
    ):
        if arrays[k].shape[1:] != shape:
            raise DatasetError(f"{path}/{demo}: {k} has per-sample shape {arrays[k].shape[1:]}; expected {shape}")
    inputs = np.concatenate(
        [
            featurize_frames(arrays["agent"]),
            featurize_frames(arrays["wrist"]),
            arrays["state"].astype(np.float32),
            arrays["action"].astype(np.float32),
        ],
        axis=-1,
    )
    a = g.attrs
    return Episode(
        key=f"{os.path.basename(path)}/{demo}",
        task=task,
        episode=int(demo.split("_")[1]),
        condition=str(a.get("condition", "")),
        config=str(a.get("config", "")),
        success=bool(a.get("success", False)),
        inputs=inputs,
        stage=arrays["stage"].astype(np.int8),
        failure=arrays["failure"].astype(np.int8),
        t=arrays["t"].astype(np.int32),
        seed=int(a.get("seed", -1)),
        perturbation=_json_attr(a, "perturbation"),
    )


def _json_attr(attrs, name: str) -> dict:
    try:
        return json.loads(attrs.get(name, "{}"))
    except (TypeError, ValueError):
        return {}


def featurize_frames(frames: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, 54) float32, in fixed-size chunks (one compilation)."""
    from corrector.features import NUM_FEATURES, featurize

    n = len(frames)
    out = np.zeros((n, NUM_FEATURES), np.float32)
    for a in range(0, n, FEATURIZE_CHUNK):
        chunk = frames[a : a + FEATURIZE_CHUNK]
        pad = FEATURIZE_CHUNK - len(chunk)
        full = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)]) if pad else chunk
        out[a : a + len(chunk)] = np.asarray(featurize(full))[: len(chunk)]
    return out


# ---- labels and windows ------------------------------------------------------------------------


def risk_labels(t: np.ndarray, failure: np.ndarray, horizon: int, exclusion: int) -> np.ndarray:
    """(T,) env steps, (T,) failure events -> (T,) int8: 1 positive, 0 negative, -1 excluded
    (definitions in the module docstring)."""
    t = np.asarray(t, np.int64)
    nxt = np.full(len(t), np.iinfo(np.int64).max, np.int64)  # env step of the next event at or after i
    upcoming = np.iinfo(np.int64).max
    for i in range(len(t) - 1, -1, -1):
        if failure[i] != 0:
            upcoming = t[i]
        nxt[i] = upcoming
    gap = nxt - t  # huge where no later event
    return np.where(gap <= horizon, 1, np.where(gap > exclusion, 0, -1)).astype(np.int8)


def onset_labels(failure: np.ndarray, stage: np.ndarray) -> np.ndarray:
    """(T,) failure events, (T,) stages -> (T,) int8 risk labels of the "onset" rule: 1 from an
    observable onset until the stage moves forward (or reaches SUCCESS), else 0."""
    from corrector.stages import Stage
    from corrector.teacher import observable_events

    onset = observable_events(failure)
    stage = np.asarray(stage, np.int64)
    out = np.zeros(len(stage), np.int8)
    alarm = False
    for i in range(len(stage)):
        forward = i > 0 and stage[i] > stage[i - 1]
        alarm = bool(onset[i]) or (alarm and not forward and stage[i] != Stage.SUCCESS)
        out[i] = alarm
    return out


def episode_labels(ep: Episode, cfg: WindowConfig) -> np.ndarray:
    """(T,) int8 risk labels of one episode under `cfg.labels`."""
    if cfg.labels == "onset":
        return onset_labels(ep.failure, ep.stage)
    return risk_labels(ep.t, ep.failure, cfg.horizon, cfg.exclusion)


def stage_targets(stage: np.ndarray) -> np.ndarray:
    """(T,) Stage -> (T,) int32 class in 0..4 (APPROACH .. PLACE) or -1 (SUCCESS etc.: no stage loss)."""
    s = np.asarray(stage, np.int32)
    return np.where((s >= 0) & (s < NUM_PREDICTED), s, -1).astype(np.int32)


def split_episodes(n: int, fractions=(0.6, 0.2, 0.2), seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode indices (train, val, test) from a seeded permutation; every part gets at least one."""
    if n < 3:
        raise DatasetError(
            f"{n} episode(s): an episode-disjoint train / val / test split needs at least 3; collect more episodes"
        )
    perm = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(fractions[1] * n)))
    n_test = max(1, int(round(fractions[2] * n)))
    n_train = n - n_val - n_test
    return np.sort(perm[:n_train]), np.sort(perm[n_train : n_train + n_val]), np.sort(perm[n_train + n_val :])


@dataclasses.dataclass
class Part:
    """One split: its episodes' samples as one table, and one window per sample."""

    episodes: list[Episode]
    table: np.ndarray  # (N, 123) float32, the episodes' samples back to back
    offsets: np.ndarray  # (E + 1,) row of each episode's first sample; the last is N
    index: np.ndarray  # (N, window) int32 rows of `table` forming the window ending at each sample
    risk: np.ndarray  # (N,) int8 1 / 0 / -1 excluded
    stage: np.ndarray  # (N,) int32 0..4 or -1
    episode: np.ndarray  # (N,) int32 episode (position in `episodes`) of each window
    t: np.ndarray | None = None  # (N,) int32 env step of each sample

    def sequences(self) -> tuple[np.ndarray, np.ndarray]:
        """Whole episodes for streaming: (E, T_max, 123) padded with their last sample, lengths (E,)."""
        lengths = np.diff(self.offsets)
        t_max = int(lengths.max())
        rows = self.offsets[:-1, None] + np.minimum(np.arange(t_max)[None], lengths[:, None] - 1)
        return self.table[rows], lengths

    def padded(self, values: np.ndarray, fill) -> np.ndarray:
        """Per-sample values (N, ...) in row order -> (E, T_max, ...), `fill` past each episode's end."""
        lengths = np.diff(self.offsets)
        t_max = int(lengths.max())
        out = np.full((len(lengths), t_max, *np.shape(values)[1:]), fill, np.asarray(values).dtype)
        valid = np.arange(t_max)[None] < lengths[:, None]
        out[valid] = values
        return out


def make_part(episodes: list[Episode], cfg: WindowConfig) -> Part:
    lengths = np.array([len(e.t) for e in episodes], np.int64)
    offsets = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    table = np.concatenate([e.inputs for e in episodes]) if episodes else np.zeros((0, 123), np.float32)
    back = np.arange(cfg.window) - (cfg.window - 1)  # -7 .. 0
    index = np.concatenate(
        [o + np.maximum(np.arange(n)[:, None] + back[None], 0) for o, n in zip(offsets[:-1], lengths)]
    ).astype(np.int32)
    risk = np.concatenate([episode_labels(e, cfg) for e in episodes])
    stage = np.concatenate([stage_targets(e.stage) for e in episodes])
    ep = np.repeat(np.arange(len(episodes)), lengths).astype(np.int32)
    t = np.concatenate([e.t for e in episodes]).astype(np.int32)
    return Part(episodes, table.astype(np.float32), offsets, index, risk, stage, ep, t)


@dataclasses.dataclass
class Splits:
    train: Part
    val: Part
    test: Part
    mean: np.ndarray  # (123,) of the training samples
    std: np.ndarray  # (123,) floored at STD_FLOOR


def split_groups(groups: np.ndarray, fractions=(0.6, 0.2, 0.2), seed: int = 0) -> tuple[np.ndarray, ...]:
    """(E,) group id (seed) per episode -> episode indices, one array per fraction: a seeded
    permutation of the distinct groups cut by `fractions` (each part at least one group), so all
    episodes of one group land in one part."""
    ids, inverse = np.unique(np.asarray(groups), return_inverse=True)
    if len(ids) < len(fractions):
        raise DatasetError(
            f"{len(ids)} distinct seed(s): a seed-disjoint split into {len(fractions)} parts needs at least "
            f"{len(fractions)}; collect with distinct seeds (train.collect --seeds distinct) or split by episode"
        )
    perm = np.random.default_rng(seed).permutation(len(ids))
    sizes = [max(1, int(round(f * len(ids)))) for f in fractions[1:]]
    cuts = np.cumsum([len(ids) - sum(sizes), *sizes])[:-1]
    return tuple(np.flatnonzero(np.isin(inverse, p)) for p in np.split(perm, cuts))


def split_indices(episodes: list[Episode], cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode indices (train, val, test) under `cfg.split_by` (module docstring)."""
    if cfg.split_by == "episode":
        return split_episodes(len(episodes), cfg.split, cfg.seed)
    seeds = np.array([e.seed for e in episodes])
    if (seeds < 0).any():
        raise DatasetError(
            f"split by {cfg.split_by}: {int((seeds < 0).sum())} episode(s) do not record their seed "
            "(demo attrs 'seed'); recollect with this version of train.collect or split by episode"
        )
    if cfg.split_by == "seed":
        return split_groups(seeds, cfg.split, cfg.seed)
    tasks = np.array([e.task for e in episodes])
    present = np.unique(tasks)
    held = np.asarray(cfg.test_tasks, np.int64)
    if not len(held):
        held = np.sort(np.random.default_rng(cfg.seed).permutation(present)[:HELD_OUT_TASKS])
    if set(held.tolist()) - set(present.tolist()) or len(np.unique(held)) >= len(present):
        raise DatasetError(
            f"split by task: held-out tasks {held.tolist()} but the collection holds tasks {present.tolist()}; "
            "hold out tasks it has and keep at least one for training"
        )
    test = np.flatnonzero(np.isin(tasks, held))
    rest = np.flatnonzero(~np.isin(tasks, held))
    train_share = cfg.split[0] / (cfg.split[0] + cfg.split[1])
    tr, va = split_groups(seeds[rest], (train_share, 1 - train_share), cfg.seed)
    return rest[tr], rest[va], test


def make_splits(episodes: list[Episode], cfg: WindowConfig = WindowConfig()) -> Splits:
    """Train / val / test parts (disjoint by episode, seed or task: `cfg.split_by`) and the
    training split's normalisation."""
    episodes = [e for e in episodes if len(e.t)]
    tr, va, te = split_indices(episodes, cfg)
    parts = [make_part([episodes[i] for i in idx], cfg) for idx in (tr, va, te)]
    train = parts[0]
    if not (train.risk >= 0).any():
        raise DatasetError("the training split has no labelled (non-excluded) window; collect longer episodes")
    mean = train.table.mean(axis=0)
    std = np.maximum(train.table.std(axis=0), STD_FLOOR)
    return Splits(*parts, mean=mean.astype(np.float32), std=std.astype(np.float32))
