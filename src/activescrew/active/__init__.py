"""activescrew.active."""
