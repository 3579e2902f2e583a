"""Everything about the host side of a repair: boundary selectors, freezing and fingerprints, recipes for
known hosts (reference and real), and a toy host with every boundary type for tests and benchmarks."""
