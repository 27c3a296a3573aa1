"""activescrew.hardware."""
