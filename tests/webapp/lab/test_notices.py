"""The noticeboard: the last few notices, numbered in order."""

from __future__ import annotations

from webapp.lab.notices import Noticeboard


def test_the_board_keeps_the_last_notices_numbered_in_order(capsys):
    board = Noticeboard(kept=2)
    for i in range(3):
        board.post(f"n{i}", "body")
    board.crash("step", RuntimeError("boom"))
    notices = board.all()
    assert [(n.seq, n.title) for n in notices] == [(3, "n2"), (4, "Internal error")]
    assert notices[-1].level == "error" and notices[-1].body == "step: RuntimeError: boom"
    assert "RuntimeError: boom" in capsys.readouterr().err
