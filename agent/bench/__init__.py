"""The learning benchmark: a grid of `ubp2 train` runs (`grid`), IQM statistics (`stats`) and
the report that aggregates the runs into docs/benchmarks.md (`report`)."""
