"""`tofjax train | eval | predict | convert`: each module has `main(argv) -> int`."""
