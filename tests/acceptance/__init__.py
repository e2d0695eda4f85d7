"""Slow acceptance tests (make test-slow; CI runs them): every test here is marked slow."""
