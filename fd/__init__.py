"""fd's application layer: the `fd` command line and `fd demo`.

Thin by design: each command parses its options, calls one stage or method function
(`pipeline`, `baselines`, `futuredet`, `reports`) and prints a summary. Nothing below imports
this package, so every stage stays usable from Python without the CLI.
"""
