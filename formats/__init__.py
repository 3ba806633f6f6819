"""The wire and file formats every process shares: one module per format."""
