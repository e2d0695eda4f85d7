"""One action per command: read, run the library, write; each returns a result."""
