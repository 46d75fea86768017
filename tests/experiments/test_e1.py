import json
import math

from PIL import Image
from tolerances import ROUNDOFF, assert_close

from tissue.experiments import e1

# The 5 x 5 unit grid, k = 1, linear springs; the centre (2, 2) moved by d, the rest held.
BENDING = [((0, 2), 2.0), ((4, 2), 2.0), ((2, 0), 2.0), ((2, 4), 2.0)]  # (i+-2, j), (i, j+-2)
REINFORCING = [((0, 0), 2 * math.sqrt(2)), ((4, 4), 2 * math.sqrt(2)),  # (i+-2, j+-2) diagonals
               ((0, 4), 2 * math.sqrt(2)), ((4, 0), 2 * math.sqrt(2))]
MOVES = {"lateral": (-0.5, 0.0),  # left by 0.5
         "diagonal": (0.5, 0.5)}  # up-right by sqrt(2)/2: (sqrt(2)/2) (1, 1)/sqrt(2)


def hand_force(springs, move):
    """Sum over the centre's springs of k (l - l0) e, e the unit vector from the centre to the
    other end (x = column, y = row), with k = 1: f = (l - l0) (q - x) / l."""
    x = (2.0 + move[0], 2.0 + move[1])
    fx = fy = 0.0
    for (row, col), l0 in springs:
        qx, qy = float(col), float(row)
        dx, dy = qx - x[0], qy - x[1]
        length = math.hypot(dx, dy)
        fx += (length - l0) * dx / length
        fy += (length - l0) * dy / length
    return [fx, fy, 0.0]


def test_e1_forces_equal_the_hand_computed_ones():
    res = e1.run()
    for move, d in MOVES.items():
        for fam, springs in (("bending", BENDING), ("reinforcing", REINFORCING)):
            assert_close(res[move][fam]["force"], hand_force(springs, d), f"E1 {move} {fam} force",
                         ROUNDOFF)
    # in closed form, lateral bending: the two row springs give 0.5 + 0.5, the two column
    # springs (length sqrt(0.5^2 + 2^2)) add 2 (l - 2) 0.5 / l along x
    l_col = math.sqrt(4.25)
    assert_close(res["lateral"]["bending"]["force"], [1 + (l_col - 2) / l_col, 0.0, 0.0],
                 "E1 lateral bending force, closed form", ROUNDOFF)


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
            assert_close(f[2], 0.0, f"E1 {move} {fam} out-of-plane force", ROUNDOFF)
    assert dia["bending"]["force"][0] == dia["bending"]["force"][1]
    out = tmp_path / "e1.png"
    e1.plot(res, out)
    with Image.open(out) as img:
        assert img.format == "PNG"
