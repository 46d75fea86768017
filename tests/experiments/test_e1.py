import json

from PIL import Image

from tissue.experiments import e1


def test_e1_directionality_claim(tmp_path):
    res = e1.run()
    json.dumps(res)
    lat, dia = res["lateral"], res["diagonal"]
    # bending restores more for the lateral move, reinforcing more for the diagonal one
    assert lat["bending"]["magnitude"] > lat["reinforcing"]["magnitude"]
    assert dia["reinforcing"]["magnitude"] > dia["bending"]["magnitude"]
    assert res["claim_holds"] is True
    # restoring: the force points against the move; by symmetry it is along it
    for move, r in (("lateral", lat), ("diagonal", dia)):
        for fam in ("bending", "reinforcing"):
            f = r[fam]["force"]
            m = res["moves"][move]
            assert sum(a * b for a, b in zip(f, m, strict=True)) < 0
            assert abs(f[2]) < 1e-12
    assert dia["bending"]["force"][0] == dia["bending"]["force"][1]
    out = tmp_path / "e1.png"
    e1.plot(res, out)
    with Image.open(out) as img:
        assert img.format == "PNG"
