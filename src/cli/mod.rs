//! The `riskcert` command line: argument parsing, summaries, benchmarks.
