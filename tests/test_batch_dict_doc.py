"""docs/BATCH_DICT.md's tables against the modules' `BATCH_READS` / `BATCH_WRITES`.

test_batch_contract ties the declarations to what real batches do; this ties the doc to the
declarations, so doc <-> declaration <-> runtime hold together. Each table row names its keys
(first column), who writes them (the producer column; the dataset table's producer is
`collate_batch`) and who reads them ("read by"). Both ways, for every module the package
registers in `pcdet_ev.registry.REGISTRIES` (detectors included: they declare what their own
code reads): every module a row names declares every key of the row, and every module that
declares a key is named in that key's row. Names are registered names or class names, three
groups (GROUPS) and a few readers outside the registries (OUTSIDE_READERS), as the doc's
section "Declared per module" describes; any other name fails, so the doc cannot drift into
prose.
"""

from __future__ import annotations

import importlib
import inspect
import re
from collections import defaultdict
from typing import Callable, Dict, FrozenSet, List, Optional, Set, Tuple

import pytest

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.datasets.collate import COLLATE_RULES
from pcdet_ev.datasets.dataset import DatasetTemplate
from pcdet_ev.models.roi_heads.roi_head_template import RoIHeadTemplate
from pcdet_ev.registry import REGISTRIES

DOC = ROOT_DIR / "docs" / "BATCH_DICT.md"
DATASET_SECTION = "From the dataset"  # the heading of the table whose producer is collate_batch
READ_BY, PRODUCER, ALSO_WRITTEN_BY = "read by", "producer", "also written by"
NOBODY = "—"

# Group names -> the registered classes they stand for (a definition, not a list of exceptions:
# each member must declare the key like a module named by itself).
GROUPS: Dict[str, Callable[[], Set[type]]] = {
    "3D backbones": lambda: {cls for _, cls in _shipped(REGISTRIES["BACKBONE_3D"])},
    "RoI heads": lambda: {
        cls for _, cls in _shipped(REGISTRIES["ROI_HEAD"]) if issubclass(cls, RoIHeadTemplate)
    },
    "detectors": lambda: {cls for _, cls in _shipped(REGISTRIES["DETECTOR"])},
}
# Readers outside the registries (they declare nothing) -> the code, whose source must name
# each key the doc says it reads.
OUTSIDE_READERS: Dict[str, str] = {
    "`generate_prediction_dicts`": (
        "pcdet_ev.datasets.dataset:DatasetTemplate.generate_prediction_dicts"
    ),
    "`prediction_entries`": "pcdet_ev.training.eval_loop:prediction_entries",
    "`pcdet_ev.training.track_prior`": "pcdet_ev.training.track_prior",
}


def _object(path: str):
    module, _, attr = path.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


def _shipped(registry) -> List[Tuple[str, type]]:
    """(name, class) of the package's own registrations (a test or a user's CUSTOM_IMPORTS may
    register more; the doc describes the package's)."""
    return [(n, c) for n, c in registry.items() if c.__module__.startswith("pcdet_ev.")]


def _declaring_classes() -> Set[type]:
    """Every registered class of the package (aliases give the same class once)."""
    return {cls for registry in REGISTRIES.values() for _, cls in _shipped(registry)}


def _declared(cls: type, attr: str) -> Set[str]:
    """The keys `cls` declares (None: a module that takes no batch_dict declares nothing)."""
    return set(getattr(cls, attr, None) or ())


def _vocabulary() -> Dict[str, Optional[FrozenSet[type]]]:
    """Name -> the classes it means, or None for a reader outside the registries."""
    names: Dict[str, Optional[FrozenSet[type]]] = {}
    for registry in REGISTRIES.values():
        for name, cls in _shipped(registry):
            names[name] = names[cls.__name__] = frozenset({cls})
    for group, members in GROUPS.items():
        names[group] = frozenset(members())
        assert names[group], f"group {group!r} has no member"
    for name in OUTSIDE_READERS:
        names[name] = None
    return names


def _split_items(cell: str) -> List[str]:
    """The comma- or semicolon-separated items of a cell, parenthesised notes dropped."""
    previous = None
    while previous != cell:
        previous, cell = cell, re.sub(r"\([^()]*\)", "", cell)
    return [item.strip() for item in re.split(r"[,;]", cell) if item.strip()]


def _resolve(cell: str, vocabulary, where: str) -> Tuple[Set[type], Set[str]]:
    """(module classes, outside readers) a producer / read-by cell names."""
    classes: Set[type] = set()
    outside: Set[str] = set()
    if cell.strip() == NOBODY:
        return classes, outside
    longest_first = sorted(vocabulary, key=len, reverse=True)
    for item in _split_items(cell):
        name = next((n for n in longest_first if item == n or item.startswith(n + " ")), None)
        assert name is not None, (
            f"{where}: {item!r} names no registered module, group ({', '.join(GROUPS)}) or "
            f"reader outside the registries ({', '.join(OUTSIDE_READERS)})"
        )
        if vocabulary[name] is None:
            outside.add(name)
        else:
            classes |= vocabulary[name]
    return classes, outside


def _rows():
    """(section heading, row keys, {column header: cell}) of each table row that names keys."""
    section, header = None, None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            section, header = line[3:].strip(), None
            continue
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
            continue
        if all(set(c) <= set("-: ") for c in cells):
            continue  # the |---| line
        assert len(cells) == len(header), f"BATCH_DICT.md: {len(cells)} cells in {line!r}"
        first = cells[0]
        keys = re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", first) if first.startswith("`") else []
        if keys:  # rows such as "event features (not stored)" describe values, not keys
            yield section, tuple(keys), dict(zip(header, cells))


@pytest.fixture(scope="module")
def doc():
    """key -> {'producers': classes, 'readers': classes, 'outside': names, 'dataset': bool}."""
    vocabulary = _vocabulary()
    table: Dict[str, dict] = {}
    for section, keys, row in _rows():
        where = f"BATCH_DICT.md row {', '.join(keys)}"
        assert READ_BY in row, f"{where}: the table has no {READ_BY!r} column"
        dataset = section.startswith(DATASET_SECTION)
        producers: Set[type] = set()
        # a dataset key may also be written by a module (its "also written by" column)
        column = ALSO_WRITTEN_BY if dataset else PRODUCER
        if not dataset or column in row:
            assert column in row, f"{where}: the table has no {column!r} column"
            producers, outside = _resolve(row[column], vocabulary, f"{where}, {column}")
            assert not outside, f"{where}: producers outside the registries {outside}"
        readers, outside = _resolve(row[READ_BY], vocabulary, f"{where}, read by")
        for key in keys:
            assert key not in table, f"BATCH_DICT.md: {key!r} has two rows"
            table[key] = {
                "producers": producers,
                "readers": readers,
                "outside": outside,
                "dataset": dataset,
            }
    return table


def test_the_doc_has_both_kinds_of_table(doc):
    assert any(row["dataset"] for row in doc.values())
    assert any(not row["dataset"] for row in doc.values())


def test_every_declared_key_is_a_row(doc):
    for cls in _declaring_classes():
        for attr in ("BATCH_READS", "BATCH_WRITES"):
            missing = _declared(cls, attr) - set(doc)
            assert not missing, f"{cls.__name__}.{attr}: no BATCH_DICT.md row for {missing}"


def test_the_dataset_table_is_what_collate_batch_gives(doc):
    # collate_batch gives each COLLATE_RULES key and adds batch_size itself
    assert '"batch_size"' in inspect.getsource(DatasetTemplate.collate_batch)
    documented = {key for key, row in doc.items() if row["dataset"]}
    given = set(COLLATE_RULES) | {"batch_size"}
    assert documented == given, f"dataset table vs collate_batch: {documented ^ given}"


def test_producers_and_writers_agree(doc):
    writers: Dict[str, Set[type]] = defaultdict(set)
    for cls in _declaring_classes():
        for key in _declared(cls, "BATCH_WRITES"):
            writers[key].add(cls)
    for key, row in doc.items():
        for cls in row["producers"]:
            assert key in _declared(cls, "BATCH_WRITES"), (
                f"BATCH_DICT.md names {cls.__name__} as a producer of {key!r}; its BATCH_WRITES "
                "does not declare it"
            )
        unnamed = writers[key] - row["producers"]
        assert not unnamed, (
            f"{sorted(c.__name__ for c in unnamed)} declare writing {key!r}; BATCH_DICT.md "
            f"does not name them as its producers"
            + (" (a dataset key: collate_batch gives it)" if row["dataset"] else "")
        )


def test_readers_and_read_by_agree(doc):
    readers: Dict[str, Set[type]] = defaultdict(set)
    for cls in _declaring_classes():
        for key in _declared(cls, "BATCH_READS"):
            readers[key].add(cls)
    for key, row in doc.items():
        for cls in row["readers"]:
            assert key in _declared(cls, "BATCH_READS"), (
                f"BATCH_DICT.md says {cls.__name__} reads {key!r}; its BATCH_READS does not "
                "declare it"
            )
        unnamed = readers[key] - row["readers"]
        assert not unnamed, (
            f"{sorted(c.__name__ for c in unnamed)} declare reading {key!r}; BATCH_DICT.md's "
            "read by column does not name them"
        )


def test_readers_outside_the_registries_name_their_keys(doc):
    used = set()
    for key, row in doc.items():
        for name in row["outside"]:
            used.add(name)
            source = inspect.getsource(_object(OUTSIDE_READERS[name]))
            assert f'"{key}"' in source, (
                f"BATCH_DICT.md says {name} reads {key!r}; {OUTSIDE_READERS[name]} never names it"
            )
    assert used == set(OUTSIDE_READERS), f"mapped, never named: {set(OUTSIDE_READERS) - used}"


@pytest.mark.parametrize(
    "cell, expected",
    [
        ("RoI heads (image branch), Ev3DOD (x, y)", ["RoI heads", "Ev3DOD"]),
        (
            "CenterHead with a RoI head; RoI heads (a (b) c)",
            ["CenterHead with a RoI head", "RoI heads"],
        ),
        ("—", ["—"]),
    ],
)
def test_split_items(cell, expected):
    assert _split_items(cell) == expected
