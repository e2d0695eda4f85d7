"""Tests of the file layer: every input error, the output plan, every write checked."""
