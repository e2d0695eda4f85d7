"""Tests of the command line: each command, its options, exit codes and batch runs."""
