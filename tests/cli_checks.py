"""What every in-process CLI test checks of a refusal: one ``error: ...`` line, exit 2."""


def one_line_error(res, *needles):
    """``res`` (the ``cli`` fixture's result) is a refusal: exit 2, one ``error:`` line on stderr,
    no traceback, not an internal error, naming each of ``needles``.  Returns the line."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    err = res.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "internal error" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err
