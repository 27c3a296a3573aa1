"""activescrew.mapping."""
