"""``ldt twin record --intersection`` takes a twin profile's name too, so a variant's scenario can be recorded."""

from __future__ import annotations

import json

import pytest

from testbed.cli import main
from testbed.twin.schema import load_log, load_log_with_metadata


def test_record_takes_a_variant_profile_and_says_so_in_the_log(tmp_path, capsys):
    out = tmp_path / "parked-long.parquet"
    assert main(["twin", "record", "--intersection", "intersection-1.parked-long", "--minutes", "0.3", "--seed", "3",
                 "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] > 0
    df, meta = load_log_with_metadata(out)
    # the base's network and lanes (datasets, load and show find them), the variant named beside them
    assert meta["intersection"] == "intersection-1" and meta["seed"] == 3
    assert meta["variant"] == "parked-long" and meta["profile"] == "intersection-1.parked-long"
    base = tmp_path / "base.parquet"
    assert main(["twin", "record", "--intersection", "1", "--minutes", "0.3", "--seed", "3", "--out", str(base),
                 "--json"]) == 0
    _, base_meta = load_log_with_metadata(base)
    assert "variant" not in base_meta and base_meta["intersection"] == "intersection-1"
    assert not load_log(base).equals(df)  # the variant's parked car is in its traffic


def test_record_refuses_an_unknown_profile_with_the_known_ones(tmp_path, capsys):
    assert main(["twin", "record", "--intersection", "no-such-junction", "--minutes", "0.1",
                 "--out", str(tmp_path / "x.parquet")]) != 0
    err = capsys.readouterr().err
    assert "no-such-junction: no such twin profile" in err and "intersection-1.parked-long" in err
    assert not (tmp_path / "x.parquet").exists()
    with pytest.raises(SystemExit):  # an empty name is the parser's
        main(["twin", "record", "--intersection", " ", "--out", str(tmp_path / "x.parquet")])
