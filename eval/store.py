"""The results store of `eval.run`: one SQLite file, `results.sqlite`, in the results folder.

Why SQLite: it is in the standard library (no new dependency), one file a researcher can copy, and
transactional: one batch's records go in with one transaction, so a killed run leaves either all of
a batch or none of it, never half a record, and a rerun resumes from what is committed. It is
queryable as it is (`sqlite3 results/NAME/results.sqlite "select config, avg(success) from episodes
group by config"`, or `pandas.read_sql("select * from episodes", sqlite3.connect(path))`).

Tables:

    episodes  one row per episode, PRIMARY KEY (suite, task, config, condition, seed, episode);
              success, steps, policy_error, n_triggers, recovery_actions, perturbation and triggers
              (JSON text: `EpisodeRecord.perturbation` / `.triggers`), onsets (JSON text:
              `EpisodeRecord.onsets`; NULL, read as None: not recorded, in rows written before the
              column existed), and how it ran: batch_wall_s (seconds of the batch it ran in),
              batch_worlds, device, finished_at (UTC ISO time)
    meta      key -> JSON value: the protocol (loop, perturbation, gate and teacher settings, policy,
              verifier checkpoint's hash, episodes per condition, schema version; `INFO_KEYS`
              such as the checkpoint's path are kept for the reader, not compared; `GROW_KEYS`,
              the episodes per condition, may be raised by a rerun to add seeds)

    store = Store.open("results/NAME", protocol)   # creates, or checks the protocol matches
    with store.writer(shard="0/10"):               # one writer per folder (or per shard)
        store.done_keys("libero_object", 0)        # {(suite, task, config, condition, seed), ...}
    store.insert(rows)                             # one transaction
    store.records(config="rule_prompt")            # [dict], JSON columns decoded

Stores written before `onsets` existed lack its column: they read as they are (onsets None, which
`eval.stats` treats as unknown, never as "no onset"), and opening one with a protocol (a resumed
run, a merge into it) adds the column, so the episodes it then stores carry their onsets.

A store is never overwritten: a file that is not a readable results store (0 bytes, truncated,
another format) fails with `StoreError` naming it. Episodes whose policy failed are not stored as
outcomes (`eval.run` leaves them out); rows of an older store that carry a `policy_error` are not
counted as done, so a rerun runs them again and replaces them.

    python -m eval.store merge results/ALL results/host0 results/host1   # pool folders of one protocol
    python -m eval.store merge results/ALL results/task0 ... results/task9   # or of one per task
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import sqlite3
import sys
from collections.abc import Iterator

from envs_mjx import cli

FILENAME = "results.sqlite"
SCHEMA_VERSION = 1
KEY = ("suite", "task", "config", "condition", "seed", "episode")
DONE_KEY = KEY[:-1]  # `episode` is a function of the others (eval.run.episode_id)
JSON_COLUMNS = ("perturbation", "triggers")
# Columns added after schema version 1 (nullable JSON text; NULL: not recorded when the row was
# written). Adding one keeps the version: older stores gain it when opened with a protocol.
LATE_COLUMNS = ("onsets",)
RUN_COLUMNS = ("batch_wall_s", "batch_worlds", "device", "finished_at")  # how it ran, not what happened
COLUMNS = (
    KEY
    + ("success", "steps", "policy_error", "n_triggers", "recovery_actions")
    + JSON_COLUMNS
    + LATE_COLUMNS
    + RUN_COLUMNS
)
LOCK_TIMEOUT_S = 30.0  # wait this long for another process's write transaction
# Protocol keys recorded for the reader but not compared on resume (the latest run's value is kept):
# where the verifier checkpoint lay on the machine that ran (its bytes are pinned by verifier.sha256),
# so a results folder copied to another machine still resumes there.
INFO_KEYS = ("verifier_path",)
# Protocol keys a rerun may raise: seeds 0..E/T-1 of a smaller run are the first seeds of a larger
# one, so `--episodes-per-condition 1000` on a folder of 500 adds seeds 50..99 per task (and 500 on
# a folder of 1000 reads what is there). The largest value asked for is kept.
GROW_KEYS = ("episodes_per_condition",)
# Settings added to a protocol entry after stores were written, with the value every earlier store
# ran under: a stored entry lacking one reads as that value, so those stores still resume. The rule
# teacher's articulation thresholds (pick-and-place tasks never read them; equal to
# `corrector.teacher.TeacherConfig`'s defaults, which a test checks).
LATE_SETTINGS = {"teacher": {"handle_dist": 0.10, "drawer_moved": 0.01, "knob_turned": 0.1}}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    suite TEXT NOT NULL, task INTEGER NOT NULL, config TEXT NOT NULL, condition TEXT NOT NULL,
    seed INTEGER NOT NULL, episode INTEGER NOT NULL,
    success INTEGER NOT NULL, steps INTEGER NOT NULL, policy_error TEXT,
    n_triggers INTEGER NOT NULL, recovery_actions INTEGER NOT NULL,
    perturbation TEXT NOT NULL, triggers TEXT NOT NULL, onsets TEXT,
    batch_wall_s REAL, batch_worlds INTEGER, device TEXT, finished_at TEXT,
    PRIMARY KEY (suite, task, config, condition, seed, episode));
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class StoreError(ValueError):
    """A results folder that cannot be used as it is (not a store, corrupt, unwritable, busy). The
    message names the file and what to do; nothing in it was changed."""


class ProtocolMismatch(StoreError):
    """The folder holds results made under other settings."""


LOCK_NAME = ".writer.lock"  # beside results.sqlite: held by every process writing the folder


class Store:
    """An open results folder. Use `Store.open`; `close` (or `with`) when done."""

    def __init__(self, folder: str, conn: sqlite3.Connection):
        self.folder, self.path, self.conn = folder, os.path.join(folder, FILENAME), conn

    @classmethod
    def open(cls, folder: str, protocol: dict | None = None) -> Store:
        """Open (and with `protocol`, create) the store in `folder`.

        With `protocol`, a new store records it; an existing one must agree on every key both have
        (ProtocolMismatch names the keys that differ), and keys it lacks are added (e.g. the verifier
        once learned_prompt joins a run). Without `protocol` the store must exist (for reading).
        """
        path = os.path.join(folder, FILENAME)
        _results_folder(folder, create=protocol is not None)
        if protocol is None and not os.path.exists(path):
            raise FileNotFoundError(f"no {FILENAME} in {folder}; write one with python -m eval.run --out {folder}")
        if os.path.exists(path):
            _check_header(path)
        try:
            conn = sqlite3.connect(path, timeout=LOCK_TIMEOUT_S)
        except sqlite3.OperationalError as e:
            raise StoreError(f"cannot create {path} ({e}); pass an --out folder you can write") from e
        try:
            with conn:
                conn.executescript(_SCHEMA)
            _check_integrity(conn, path)
        except sqlite3.DatabaseError as e:
            conn.close()
            raise StoreError(
                f"{path} is not a readable results store ({e}); it was left untouched: move it "
                "away (or restore a copy) and rerun"
            ) from e
        except StoreError:
            conn.close()
            raise
        store = cls(folder, conn)
        if protocol is not None:
            try:
                store._agree(protocol)
                _add_late_columns(conn, path)
            except BaseException:
                conn.close()
                raise
        return store

    def check(self, protocol: dict) -> tuple[dict, dict]:
        """Raise ProtocolMismatch, naming the settings, where `protocol` disagrees with the stored one
        (the check `open` makes before it writes anything). -> (wanted, stored) protocols."""
        want = {"schema_version": SCHEMA_VERSION, **protocol}
        have = self.protocol()
        for key, late in LATE_SETTINGS.items():
            if isinstance(have.get(key), dict) and isinstance(want.get(key), dict):
                have[key] = {**{k: v for k, v in late.items() if k in want[key]}, **have[key]}
        diff = [
            k
            for k in want
            if k in have and k not in INFO_KEYS + GROW_KEYS and _canonical(have[k]) != _canonical(want[k])
        ]
        if diff:
            lines = "\n".join(
                f"  {name}: stored {a}, requested {b}" for k in diff for name, a, b in _differences(k, have[k], want[k])
            )
            raise ProtocolMismatch(
                f"{self.folder} holds results of another protocol; these settings differ:\n{lines}\n"
                f"use a new --out folder, or rerun with the stored settings to resume"
            )
        return want, have

    def _agree(self, protocol: dict) -> None:
        want, have = self.check(protocol)
        new = {k: v for k, v in want.items() if k not in have or k in INFO_KEYS}
        new.update({k: want[k] for k in GROW_KEYS if k in have and k in want and want[k] > have[k]})
        with self.conn:
            self.conn.executemany(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", [(k, _canonical(v)) for k, v in new.items()]
            )

    def protocol(self) -> dict:
        return {k: json.loads(v) for k, v in self.conn.execute("SELECT key, value FROM meta")}

    def done_keys(self, suite: str | None = None, task: int | None = None) -> set[tuple]:
        """{(suite, task, config, condition, seed)} of the stored outcomes (of one suite / task); rows
        with a `policy_error` are not outcomes and are left for a rerun."""
        where, args = _where(suite=suite, task=task)
        where = f"{where} AND policy_error IS NULL" if where else " WHERE policy_error IS NULL"
        return set(self.conn.execute(f"SELECT {', '.join(DONE_KEY)} FROM episodes{where}", args))

    def errored(self) -> int:
        """Rows that carry a `policy_error` (an older store's; a rerun replaces them)."""
        return self.conn.execute("SELECT COUNT(*) FROM episodes WHERE policy_error IS NOT NULL").fetchone()[0]

    def insert(self, rows: list[dict]) -> None:
        """All rows (see `row`) in one transaction: all are stored or, on any error, none. A row
        replaces a stored row of its key only where that one carries a `policy_error`."""
        with self.conn:
            keys = [tuple(r[c] for c in KEY) for r in rows]
            self.conn.executemany(
                f"DELETE FROM episodes WHERE {' AND '.join(f'{c} = ?' for c in KEY)} AND policy_error IS NOT NULL", keys
            )
            self.conn.executemany(
                f"INSERT INTO episodes ({', '.join(COLUMNS)}) VALUES ({', '.join('?' * len(COLUMNS))})",
                [tuple(r.get(c) if c in LATE_COLUMNS else r[c] for c in COLUMNS) for r in rows],
            )

    def writer(self, shard: str | None = None):
        """`writer_lock` of this store's folder."""
        return writer_lock(self.folder, shard)

    def records(self, **filters) -> list[dict]:
        """Rows as dicts (success as bool, JSON columns decoded; a late column's NULL, or a store
        without it, as None), in key order; filters are column=value."""
        where, args = _where(**filters)
        cur = self.conn.execute(f"SELECT {_select(self.conn)} FROM episodes{where} ORDER BY {', '.join(KEY)}", args)
        out = []
        for values in cur:
            r = dict(zip(COLUMNS, values))
            r["success"] = bool(r["success"])
            for c in JSON_COLUMNS + LATE_COLUMNS:
                if r[c] is None and c in LATE_COLUMNS:
                    continue
                try:
                    r[c] = json.loads(r[c])
                except (TypeError, ValueError) as e:
                    key = ", ".join(f"{k}={r[k]}" for k in KEY)
                    raise StoreError(
                        f"{self.path}: episode ({key}) has unreadable {c} JSON ({e}); the store was "
                        "edited or damaged: delete that row (sqlite3) and rerun eval.run to redo it"
                    ) from e
            out.append(r)
        return out

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def writer_lock(folder: str, shard: str | None = None) -> Iterator[None]:
    """Holds `folder`'s writer lock while the block writes: a second writer of the same folder (or
    of the same `shard`, "I/N") fails at once with StoreError, before it changes anything. Shards of
    one folder write side by side (their keys are disjoint); a run without a shard excludes every
    other writer. The lock is an advisory `flock`, released when the process ends however it ends."""
    _results_folder(folder, create=True)
    path = os.path.join(folder, LOCK_NAME)
    files = []
    try:
        files.append(_flock(path, shared=shard is not None, what=f"{folder} (a run without --shard)"))
        if shard is not None:
            tag = shard.replace("/", "-of-")
            files.append(_flock(f"{path}.{tag}", shared=False, what=f"shard {shard} of {folder}"))
        yield
    finally:
        for f in reversed(files):
            f.close()


def row(
    suite: str,
    task: int,
    config: str,
    episode: int,
    record: dict,
    wall_s: float | None = None,
    worlds: int | None = None,
    device: str | None = None,
) -> dict:
    """One `episodes` row from an `EpisodeRecord.as_dict()`."""
    return {
        "suite": suite,
        "task": int(task),
        "config": config,
        "condition": record["condition"],
        "seed": int(record["seed"]),
        "episode": int(episode),
        "success": int(bool(record["success"])),
        "steps": int(record["steps"]),
        "policy_error": record["policy_error"],
        "n_triggers": len(record["triggers"]),
        "recovery_actions": int(record["recovery_actions"]),
        "perturbation": json.dumps(record["perturbation"], sort_keys=True),
        "triggers": json.dumps(record["triggers"], sort_keys=True),
        # a record without onsets (made by code that did not record them) stores NULL: unknown
        "onsets": json.dumps(record["onsets"]) if record.get("onsets") is not None else None,
        "batch_wall_s": wall_s,
        "batch_worlds": worlds,
        "device": device,
        "finished_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _select(conn: sqlite3.Connection) -> str:
    """The SELECT list of COLUMNS for this store: a late column it lacks reads as NULL."""
    have = {info[1] for info in conn.execute("PRAGMA table_info(episodes)")}
    return ", ".join(c if c in have or c not in LATE_COLUMNS else f"NULL AS {c}" for c in COLUMNS)


def _add_late_columns(conn: sqlite3.Connection, path: str) -> None:
    """Adds the LATE_COLUMNS a store written before them lacks (their rows keep NULL: not recorded)."""
    have = {info[1] for info in conn.execute("PRAGMA table_info(episodes)")}
    try:
        with conn:
            for c in LATE_COLUMNS:
                if c not in have:
                    conn.execute(f"ALTER TABLE episodes ADD COLUMN {c} TEXT")
    except sqlite3.OperationalError as e:
        raise StoreError(
            f"cannot add the {', '.join(LATE_COLUMNS)} column(s) to {path} ({e}); check it is writable"
        ) from e


def _results_folder(folder: str, create: bool) -> None:
    """StoreError if `folder` is a file; with `create`, makes it (StoreError if it cannot be made)."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise StoreError(f"{folder} is a file, not a results folder; pass a folder path to --out")
    if create:
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as e:
            raise StoreError(f"cannot create {folder} ({e.strerror or e}); pass an --out folder you can write") from e


_SQLITE_MAGIC = b"SQLite format 3\x00"  # the first 16 bytes of every SQLite 3 database file


def _check_header(path: str) -> None:
    """StoreError unless `path` starts like an SQLite database (a 0-byte file is refused too: SQLite
    would silently make it a new, empty store)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(_SQLITE_MAGIC))
    except OSError as e:
        raise StoreError(f"cannot read {path} ({e}); check its permissions") from e
    if head != _SQLITE_MAGIC:
        what = "is empty (0 bytes)" if not head else "is not an SQLite database"
        raise StoreError(f"{path} {what}; it was left untouched: move it away (or restore a copy) and rerun")


def _check_integrity(conn: sqlite3.Connection, path: str) -> None:
    """StoreError naming what SQLite found if the file is damaged (e.g. truncated by a full disk)."""
    found = [r[0] for r in conn.execute("PRAGMA quick_check")]
    if found != ["ok"]:
        raise StoreError(
            f"{path} is damaged ({'; '.join(found[:3])}); it was left untouched: move it away (or "
            "restore a copy) and rerun"
        )


def _flock(path: str, shared: bool, what: str):
    """An open file holding an flock on `path` (shared or exclusive), or StoreError if another
    process holds a conflicting one."""
    f = open(path, "a+")  # held open for the lock's lifetime; the caller closes it
    try:
        fcntl.flock(f, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise StoreError(
            f"another process is writing {what}; wait for it to finish (or stop it), or write to another --out folder"
        ) from None
    return f


def _canonical(value) -> str:
    """JSON text with sorted keys (tuples and lists alike), for comparing settings."""
    return json.dumps(value, sort_keys=True)


def _differences(name: str, have, want) -> list[tuple[str, str, str]]:
    """[(dotted key, stored, requested)] of the leaves that differ."""
    if isinstance(have, dict) and isinstance(want, dict):
        return [d for k in sorted(set(have) | set(want)) for d in _differences(f"{name}.{k}", have.get(k), want.get(k))]
    return [(name, _canonical(have), _canonical(want))] if _canonical(have) != _canonical(want) else []


def _where(**filters) -> tuple[str, list]:
    items = [(k, v) for k, v in filters.items() if v is not None]
    bad = [k for k, _ in items if k not in COLUMNS]
    if bad:
        raise ValueError(f"unknown column(s) {bad}; columns are {', '.join(COLUMNS)}")
    if not items:
        return "", []
    return " WHERE " + " AND ".join(f"{k} = ?" for k, _ in items), [v for _, v in items]


def merge(out: str, folders: list[str]) -> int:
    """Pool the episodes of results folders run under one protocol (e.g. one per host, each with
    other --suites / --conditions / --configs) into `out`, created or extended. Every folder's
    protocol must agree with `out`'s (ProtocolMismatch names what differs); an episode already in
    `out` is skipped if its record is the same and refused (ValueError) if not (a late column
    one of them did not record is not compared; `out`'s row is kept). One transaction per folder.

    Folders may also split the tasks (one process per task, `--tasks 3 --episodes-per-condition
    50`): where their --tasks differ, `out` is bound to the union, its episodes per condition to
    the seeds per task times the union's size, as if one run of `--tasks 0,...,9
    --episodes-per-condition 500` had made them; every folder must give each of its tasks the same
    seeds (`pooled_tasks`). -> episodes added."""
    protos, rows_of = {}, {}
    for folder in folders:
        with Store.open(folder) as src:
            protos[folder] = {k: v for k, v in src.protocol().items() if k != "schema_version"}
            rows_of[folder] = [
                dict(zip(COLUMNS, values)) for values in src.conn.execute(f"SELECT {_select(src.conn)} FROM episodes")
            ]
    if os.path.exists(os.path.join(out, FILENAME)):
        with Store.open(out) as dst:
            protos[out] = {k: v for k, v in dst.protocol().items() if k != "schema_version"}
    pooled = pooled_tasks(protos)
    if pooled and out in protos and protos[out].get("tasks") != pooled["tasks"]:
        with Store.open(out) as dst, dst.writer():  # rebind out to the union, once every folder agrees
            for folder in folders:
                dst.check({**protos[folder], **pooled, "tasks": protos[out]["tasks"]})
            with dst.conn:
                dst.conn.executemany(
                    "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                    [(k, _canonical(v)) for k, v in pooled.items()],
                )
    added = 0
    for folder in folders:
        proto, rows = {**protos[folder], **pooled}, rows_of[folder]
        with Store.open(out, proto) as dst, dst.writer():
            have = {
                tuple(r[c] for c in KEY): r
                for r in (dict(zip(COLUMNS, v)) for v in dst.conn.execute(f"SELECT {', '.join(COLUMNS)} FROM episodes"))
            }
            new = []
            for r in rows:
                old = have.get(tuple(r[c] for c in KEY))
                if old is None:
                    new.append(r)
                elif any(
                    old[c] != r[c] and not (c in LATE_COLUMNS and None in (old[c], r[c]))  # NULL: not recorded
                    for c in COLUMNS
                    if c not in RUN_COLUMNS
                ):
                    raise ValueError(
                        f"{folder} and {out} hold different records of episode "
                        f"{dict((c, r[c]) for c in KEY)}; they were not run the same way"
                    )
            dst.insert(new)
            added += len(new)
    return added


def pooled_tasks(protocols: dict[str, dict]) -> dict:
    """{"tasks", "episodes_per_condition"} binding a merge of folders (name -> protocol) whose
    --tasks differ, or {} where they agree. Each --tasks must list task indices ("0,3"; "all" or
    BDDL stems name no fixed set) and each folder give its tasks the same seeds per task
    (episodes per condition / tasks); the union's tasks are listed in order. ProtocolMismatch
    otherwise, naming the folders."""
    named = {f: p["tasks"] for f, p in protocols.items() if "tasks" in p}
    if len(set(named.values())) <= 1:
        return {}
    union, per_task = set(), {}
    for folder, text in named.items():
        tokens = [t.strip() for t in str(text).split(",") if t.strip()]
        if not tokens or not all(t.isdigit() for t in tokens):
            raise ProtocolMismatch(
                f"{folder} ran --tasks {text!r} and the other folders other tasks; folders of different --tasks "
                "pool only when each lists task indices (e.g. --tasks 3): rerun with indices, or merge into separate folders"
            )
        episodes = protocols[folder].get("episodes_per_condition")
        if not isinstance(episodes, int) or episodes % len(tokens):
            raise ProtocolMismatch(
                f"{folder}: {episodes} episodes per condition over tasks {text!r} is no whole seed count"
            )
        per_task[folder] = episodes // len(tokens)
        union.update(int(t) for t in tokens)
    if len(set(per_task.values())) > 1:
        listing = ", ".join(f"{f}: {n}" for f, n in per_task.items())
        raise ProtocolMismatch(
            f"the folders give their tasks different seed counts ({listing} seeds per task); a pooled table "
            "would weight the tasks unequally: rerun them with one --episodes-per-condition per task"
        )
    tasks = sorted(union)
    return {"tasks": ",".join(map(str, tasks)), "episodes_per_condition": next(iter(per_task.values())) * len(tasks)}


@cli.command
def main(argv=None) -> int:
    ap = cli.parser("Results store tools.")
    sub = ap.add_subparsers(dest="what", required=True)
    m = sub.add_parser("merge", help="pool results folders of one protocol into OUT")
    m.add_argument("out")
    m.add_argument("folders", nargs="+")
    args = ap.parse_args(argv)
    with cli.bad_input():
        n = merge(args.out, args.folders)
    cli.emit({"out": args.out, "added": n})
    return 0


if __name__ == "__main__":
    sys.exit(main())
