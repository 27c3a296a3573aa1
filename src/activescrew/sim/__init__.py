"""activescrew.sim."""
