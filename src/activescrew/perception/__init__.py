"""activescrew.perception."""
