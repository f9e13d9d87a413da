"""The report's verdicts on the paper's five claims (report.claims_table), on rows made to order: each
verdict follows its numbers, and a claim whose rows are missing, partial or ambiguous is not measured."""
from __future__ import annotations

import report
from evaluate import DATASETS

SMALL, LARGE = "SmolLM2-135M-Instruct.Q4_1", "gemma-3-270m-q4_k_m"


def records(successes: int, n: int = 100) -> list[dict]:
    return [{"success": i < successes, "executable": True, "error_type": None, "goal_status": {}, "plan": ["x"]}
            for i in range(n)]


def row(cells: dict, model: str, method: str, by_set: dict | int, adapter: str | None = None,
        sets=DATASETS) -> None:
    """A fine-tuned row of `method` on `model`: SR per set (`by_set`, or one SR for every set)."""
    by_set = by_set if isinstance(by_set, dict) else {d: by_set for d in DATASETS}
    key = (method, f"{model}, +{adapter or model[:6] + '-' + method}, N=0")
    cells[key] = {d: {"records": records(by_set[d])} for d in sets}


def sets(short: int, long: int) -> dict:
    return {d: long if d == "longtasks" else short for d in DATASETS}


def verdicts(cells: dict) -> dict:
    _, rows = report.claims_table(cells, report.load_paper())
    return {(r[0].split(".")[0], r[1]): r[3] for r in rows}


def paper_like(cells: dict) -> None:
    """A weak model where MLDT leads a little, and a strong one as the paper has it on every claim."""
    for method, sr in (("mldt", sets(30, 0)), ("embodied", sets(20, 0)), ("react", 17), ("mldt-goal", 5),
                       ("mldt-task", 3)):
        row(cells, SMALL, method, sr)
    for method, sr in (("mldt", sets(95, 90)), ("embodied", sets(80, 2)), ("react", sets(70, 1)),
                       ("mldt-goal", 60), ("mldt-task", 70)):
        row(cells, LARGE, method, sr)


def test_each_verdict_follows_its_numbers():
    cells = {}
    paper_like(cells)
    v = verdicts(cells)
    assert v["1", "SmolLM2 135M"].startswith("the order holds; the lead, ")            # 22.5 over 17: below the paper's 16
    assert v["1", "Gemma 3 270M"] == "holds"                                          # 93.75 over 60.5
    assert v["2", "SmolLM2 135M"] == "does not hold"                                  # 15 < 17
    assert v["2", "Gemma 3 270M"] == "holds"
    assert v["3", "SmolLM2 135M"] == "does not hold: a baseline does not fail"        # ReAct 17 on LongTasks
    assert v["3", "Gemma 3 270M"] == "holds"
    assert v["4", "SmolLM2 135M"].startswith("MLDT is above both, but")              # MLDT-goal 5 > MLDT-task 3
    assert v["4", "Gemma 3 270M"] == "holds"
    assert v["5", "all models"] == "does not hold"      # the weak model +5.5 over 17, the strong +33.25 over 60.5


def test_the_gain_shrinking_with_strength_holds_claim_5():
    cells = {}
    for model, (mldt, embodied, react) in ((SMALL, (40, 10, 12)), (LARGE, (60, 50, 55))):
        for method, sr in (("mldt", mldt), ("embodied", embodied), ("react", react)):
            row(cells, model, method, sr)
    v = verdicts(cells)
    assert v["5", "all models"] == "holds"                 # +28 on the weaker, +5 on the stronger
    assert v["4", "SmolLM2 135M"].startswith("not measured: no fine-tuned MLDT-goal, MLDT-task row")


def test_missing_partial_and_ambiguous_rows_are_not_measured():
    cells = {}
    paper_like(cells)
    del cells[next(k for k in cells if k[0] == "react" and SMALL in k[1])]
    row(cells, SMALL, "react", 17, sets=DATASETS[:3])                   # three sets only: not all 400 tasks
    row(cells, LARGE, "embodied", 10, adapter="gemma3-270m-embodied-retrained")   # a second Embodied adapter
    v = verdicts(cells)
    for claim in "123":
        assert v[claim, "SmolLM2 135M"].startswith("not measured"), claim
        assert v[claim, "Gemma 3 270M"].startswith("not measured"), claim
    assert v["4", "Gemma 3 270M"] == "holds"
    assert v["5", "all models"].startswith("not measured: needs two models")


def test_rows_with_demos_are_not_the_fine_tuned_rows():
    cells = {}
    paper_like(cells)
    cells = {(m, c.replace("N=0", "N=3")) if m == "mldt" else (m, c): v for (m, c), v in cells.items()}
    assert all(v.startswith("not measured") for (claim, _), v in verdicts(cells).items() if claim != "2")
