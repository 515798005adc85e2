import pytest
from statemachine.exceptions import TransitionNotAllowed

from orchestrator.machine import TABLE, ProtocolMachine


def test_the_written_table_is_the_machine():
    """TABLE is the machine: every (event, source, target) in it exists, and nothing else does."""
    m = ProtocolMachine()
    declared = {(e, s, t) for e, pairs in TABLE.items() for s, t in pairs}
    actual = {(e, tr.source.id, tr.target.id) for st in m.states for tr in st.transitions for e in tr.events}
    assert declared == actual


def test_one_cycle_reports_every_transition():
    seen = []
    m = ProtocolMachine(lambda e, s, t: seen.append((e, s, t)))
    for event in ("start", "tared", "dug", "moved", "held", "dumped", "photographed", "fill_complete", "emptied"):
        m.send(event)
    assert m.state == "tare"
    assert [e for e, _, _ in seen][:3] == ["start", "tared", "dug"]
    assert all(type(e) is str for e, _, _ in seen)  # events go into JSON and across processes
    assert len(seen) == 9


def test_illegal_order_is_refused():
    m = ProtocolMachine()
    m.send("start")
    m.send("tared")
    with pytest.raises(TransitionNotAllowed):
        m.send("dumped")  # dumping before moving and holding
    assert m.state == "dig"


def test_a_paused_cycle_resumes_into_its_record():
    m = ProtocolMachine()
    for event in ("start", "tared", "dug", "pause"):
        m.send(event)
    assert m.state == "paused"
    m.send("resume")
    assert m.state == "record"
