"""activescrew.detection."""
