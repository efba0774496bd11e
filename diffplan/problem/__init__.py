"""The problem model: the YAML reader (located errors, overrides), the options, the expressions."""
