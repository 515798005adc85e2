import io
import os

import pytest

from drivers.base import Operator
from drivers.errors import DriverTimeout
from drivers.operator.unattended import ConsoleOperator, UnattendedOperator


def test_unattended_operator_performs_the_step():
    done = []
    op = UnattendedOperator({"empty_box": lambda: done.append(1)})
    assert isinstance(op, Operator)
    assert op.request("empty_box", "empty it") is True
    assert done == [1] and op.log == ["empty_box"]


def test_console_operator_confirms_and_declines():
    out = io.StringIO()
    assert ConsoleOperator(io.StringIO("\n"), out).request("place_box", "put the box on the cells", 5) is True
    assert "place_box" in out.getvalue()
    assert ConsoleOperator(io.StringIO("n\n"), io.StringIO()).request("empty_box", "x", 5) is False


def test_console_operator_times_out_when_nobody_answers():
    r, w = os.pipe()  # a reader that never gets a line
    stream = os.fdopen(r)
    try:
        with pytest.raises(DriverTimeout, match="empty_box"):
            ConsoleOperator(stream, io.StringIO()).request("empty_box", "x", timeout_s=0.2)
    finally:
        os.close(w)  # EOF ends the waiting reader thread before the stream is closed
        stream.close()
