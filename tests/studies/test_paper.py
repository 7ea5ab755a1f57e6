"""tofjax.studies.paper: the packaged numbers are the paper's, as PAPER_TABLES.md gives them."""

from tofjax.studies import paper


def test_packaged_numbers_equal_the_shared_tables(shared_dir):
    from_file = paper.read_tables(str(shared_dir / "reference" / "PAPER_TABLES.md"))
    assert from_file == paper.tables()
    assert sorted(paper.ABLATION) == ["A", "B", "C", "D", "E", "F", "F_sparse_to_dense"]
    assert paper.shared_tables_path() == str(shared_dir / "reference" / "PAPER_TABLES.md")


def test_claims_name_rows_that_exist():
    from tofjax.models.toformer import ABLATION_ROWS, PAPER_GFLOPS_480x640

    for _, better, worse in paper.PAIRS:
        assert better in ABLATION_ROWS and worse in ABLATION_ROWS
    assert {r: v["gflops"] for r, v in paper.ABLATION.items() if "gflops" in v} == PAPER_GFLOPS_480x640
