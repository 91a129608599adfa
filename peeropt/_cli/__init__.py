"""The `peeropt` command line: `main` builds the parser; each other module adds one command."""
