"""The results store refuses what it cannot use and never overwrites it; policy failures are not
outcomes; one writer per folder (or shard); stores written before `onsets` existed read (onsets
unknown) and resume."""

from __future__ import annotations

import os
import re
import sqlite3

import pytest

from eval import store as store_mod
from eval.store import Store, StoreError

PROTOCOL = {"policy": "scripted", "episodes_per_condition": 2}


def record(seed: int, success=True, policy_error=None) -> dict:
    return {
        "condition": "clean",
        "seed": seed,
        "success": success,
        "steps": 10,
        "policy_error": policy_error,
        "triggers": [],
        "recovery_actions": 0,
        "perturbation": {"target": None},
    }


def rows(*recs) -> list[dict]:
    return [store_mod.row("libero_object", 0, "no_assist", r["seed"], r) for r in recs]


def make_store(folder, *recs) -> str:
    with Store.open(str(folder), PROTOCOL) as s:
        s.insert(rows(*recs))
    return os.path.join(folder, store_mod.FILENAME)


@pytest.mark.parametrize(
    "content, says",
    [
        (b"", "is empty (0 bytes)"),
        (b"not a database at all" * 10, "is not an SQLite database"),
    ],
)
def test_a_store_that_is_not_one_is_refused_and_left_untouched(tmp_path, content, says):
    path = tmp_path / store_mod.FILENAME
    path.write_bytes(content)
    for protocol in (PROTOCOL, None):
        with pytest.raises(StoreError, match=re.escape(says)):
            Store.open(str(tmp_path), protocol)
    assert path.read_bytes() == content


def test_a_truncated_store_is_refused_and_left_untouched(tmp_path):
    path = make_store(tmp_path, *(record(i) for i in range(400)))
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    damaged = open(path, "rb").read()
    with pytest.raises(StoreError, match="left untouched"):
        Store.open(str(tmp_path), PROTOCOL)
    assert open(path, "rb").read() == damaged


def test_out_naming_a_file_or_an_unwritable_place(tmp_path):
    f = tmp_path / "results"
    f.write_text("x")
    with pytest.raises(StoreError, match="is a file, not a results folder"):
        Store.open(str(f), PROTOCOL)
    with pytest.raises(StoreError, match="cannot create"):
        Store.open(str(f / "sub"), PROTOCOL)


def test_corrupt_json_in_a_record_names_the_episode(tmp_path):
    path = make_store(tmp_path, record(0), record(1))
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE episodes SET triggers = '[{broken' WHERE seed = 1")
    with Store.open(str(tmp_path)) as s, pytest.raises(StoreError, match=r"seed=1.*unreadable triggers JSON"):
        s.records()


def test_policy_errors_are_not_done_and_a_rerun_replaces_them(tmp_path):
    make_store(tmp_path, record(0), record(1, success=False, policy_error="server gone"))
    with Store.open(str(tmp_path), PROTOCOL) as s:
        assert {k[4] for k in s.done_keys()} == {0}
        assert s.errored() == 1
        s.insert(rows(record(1)))
        assert s.errored() == 0
        assert [r["success"] for r in s.records()] == [True, True]
        with pytest.raises(sqlite3.IntegrityError):  # an outcome is never replaced
            s.insert(rows(record(0, success=False)))


def test_one_writer_per_folder_and_per_shard(tmp_path):
    make_store(tmp_path, record(0))
    with Store.open(str(tmp_path)) as a, Store.open(str(tmp_path)) as b:
        with a.writer():
            with pytest.raises(StoreError, match="another process is writing"):
                with b.writer():
                    pass
            with pytest.raises(StoreError, match="another process is writing"):
                with b.writer(shard="0/2"):
                    pass
        with a.writer(shard="0/2"), b.writer(shard="1/2"):  # shards write side by side
            with pytest.raises(StoreError, match="shard 0/2"):
                with Store.open(str(tmp_path)) as c, c.writer(shard="0/2"):
                    pass
        with b.writer():  # released
            pass


# The episodes table as stores were written before `onsets` existed.
V1_SCHEMA = """
CREATE TABLE episodes (
    suite TEXT NOT NULL, task INTEGER NOT NULL, config TEXT NOT NULL, condition TEXT NOT NULL,
    seed INTEGER NOT NULL, episode INTEGER NOT NULL,
    success INTEGER NOT NULL, steps INTEGER NOT NULL, policy_error TEXT,
    n_triggers INTEGER NOT NULL, recovery_actions INTEGER NOT NULL,
    perturbation TEXT NOT NULL, triggers TEXT NOT NULL,
    batch_wall_s REAL, batch_worlds INTEGER, device TEXT, finished_at TEXT,
    PRIMARY KEY (suite, task, config, condition, seed, episode));
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


def old_store(folder) -> str:
    """A store of the layout before `onsets`, holding seed 0 (written as that code wrote it)."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, store_mod.FILENAME)
    old = [c for c in store_mod.COLUMNS if c not in store_mod.LATE_COLUMNS]
    with sqlite3.connect(path) as conn:
        conn.executescript(V1_SCHEMA)
        conn.executemany(
            "INSERT INTO meta (key, value) VALUES (?, ?)",
            [(k, store_mod._canonical(v)) for k, v in {"schema_version": 1, **PROTOCOL}.items()],
        )
        (r,) = rows(record(0))
        conn.execute(
            f"INSERT INTO episodes ({', '.join(old)}) VALUES ({', '.join('?' * len(old))})", [r[c] for c in old]
        )
    conn.close()
    return path


def test_onsets_are_stored_and_a_record_without_them_reads_as_unknown(tmp_path):
    """[] (no onset) and a list are stored as they are; a record without onsets reads back None."""
    make_store(tmp_path, {**record(0), "onsets": [12, 40]}, {**record(1), "onsets": []}, record(2))
    with Store.open(str(tmp_path)) as s:
        assert [r["onsets"] for r in s.records()] == [[12, 40], [], None]


def test_a_store_written_before_onsets_reads_and_resumes(tmp_path):
    path = old_store(tmp_path)
    before = open(path, "rb").read()
    with Store.open(str(tmp_path)) as s:  # reading leaves the file as it is
        (r,) = s.records()
        assert r["seed"] == 0 and r["onsets"] is None and r["triggers"] == []
    assert open(path, "rb").read() == before
    with Store.open(str(tmp_path), PROTOCOL) as s:  # a resumed run adds the column
        s.insert(rows({**record(1), "onsets": [7]}))
        assert [(r["seed"], r["onsets"]) for r in s.records()] == [(0, None), (1, [7])]
    merged = str(tmp_path / "merged")  # merging it elsewhere keeps the unknown unknown
    assert store_mod.merge(merged, [str(tmp_path)]) == 2
    with Store.open(merged) as s:
        assert [r["onsets"] for r in s.records()] == [None, [7]]
    assert store_mod.merge(merged, [str(tmp_path)]) == 0  # the same records again: nothing added
    known = str(tmp_path / "known")  # a folder that recorded seed 0's onsets: the unknown ones agree
    make_store(known, {**record(0), "onsets": [3]})
    assert store_mod.merge(known, [str(tmp_path)]) == 1
    with Store.open(known) as s:
        assert [r["onsets"] for r in s.records()] == [[3], [7]]


def test_a_protocol_entry_written_before_a_late_setting_resumes(tmp_path):
    """A stored teacher entry without the articulation thresholds reads as their defaults: the same
    protocol resumes; another value of one of them is refused by name."""
    import dataclasses

    from corrector.teacher import TeacherConfig

    current = dataclasses.asdict(TeacherConfig())
    assert store_mod.LATE_SETTINGS["teacher"] == {k: current[k] for k in store_mod.LATE_SETTINGS["teacher"]}
    old = {k: v for k, v in current.items() if k not in store_mod.LATE_SETTINGS["teacher"]}
    Store.open(str(tmp_path / "r"), {"teacher": old}).close()
    Store.open(str(tmp_path / "r"), {"teacher": current}).close()
    with pytest.raises(store_mod.ProtocolMismatch, match="handle_dist"):
        Store.open(str(tmp_path / "r"), {"teacher": {**current, "handle_dist": 0.2}})


def task_store(folder, tasks: str, episodes: int, task_seeds: dict[int, list[int]]) -> str:
    with Store.open(str(folder), {**PROTOCOL, "tasks": tasks, "episodes_per_condition": episodes}) as s:
        s.insert(
            [
                store_mod.row("libero_object", t, "no_assist", seed, record(seed))
                for t, ss in task_seeds.items()
                for seed in ss
            ]
        )
    return str(folder)


def test_folders_of_one_task_each_merge_into_the_run_of_all(tmp_path):
    """One folder per task (`--tasks T --episodes-per-condition 2`) pools into a store bound to
    the union (tasks "0,1,2", 6 episodes per condition, as one run of the three would be); a later
    folder of a fourth task extends it; other seed counts per task, overlapping "all" or a folder
    that disagrees elsewhere are refused, and a refused merge leaves the pooled store as it was."""
    a = task_store(tmp_path / "t0", "0", 2, {0: [0, 1]})
    b = task_store(tmp_path / "t2", "2", 2, {2: [0, 1]})
    c = task_store(tmp_path / "t1", "1", 2, {1: [0, 1]})
    out = str(tmp_path / "all")
    assert store_mod.merge(out, [a, b, c]) == 6
    with Store.open(out) as s:
        assert s.protocol()["tasks"] == "0,1,2" and s.protocol()["episodes_per_condition"] == 6
        assert {k[1] for k in s.done_keys()} == {0, 1, 2}
    with Store.open(out, {**PROTOCOL, "tasks": "0,1,2", "episodes_per_condition": 6}):
        pass  # eval.run --tasks 0,1,2 --episodes-per-condition 6 resumes in it
    d = task_store(tmp_path / "t3", "3", 2, {3: [0, 1]})
    assert store_mod.merge(out, [d]) == 2
    with Store.open(out) as s:
        assert s.protocol()["tasks"] == "0,1,2,3" and s.protocol()["episodes_per_condition"] == 8

    before = open(os.path.join(out, store_mod.FILENAME), "rb").read()
    three = task_store(tmp_path / "t4", "4", 3, {4: [0, 1, 2]})
    with pytest.raises(store_mod.ProtocolMismatch, match="seeds per task"):
        store_mod.merge(out, [three])
    every = task_store(tmp_path / "every", "all", 20, {5: [0, 1]})
    with pytest.raises(store_mod.ProtocolMismatch, match="task indices"):
        store_mod.merge(out, [every])
    with Store.open(str(tmp_path / "t5"), {"policy": "noop", "tasks": "5", "episodes_per_condition": 2}) as s:
        s.insert([store_mod.row("libero_object", 5, "no_assist", 0, record(0))])
    with pytest.raises(store_mod.ProtocolMismatch, match="policy"):
        store_mod.merge(out, [str(tmp_path / "t5")])
    assert open(os.path.join(out, store_mod.FILENAME), "rb").read() == before
