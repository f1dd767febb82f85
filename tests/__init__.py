"""parscale's test suite (a package, so that ``tests.support`` imports normally)."""
