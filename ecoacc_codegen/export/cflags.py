"""The flags every build of the exported C keeps: C99, the warning rules as errors, and no
fused multiply-add (``-ffp-contract=off``), so every build rounds as the golden data does."""

CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-ffp-contract=off")
