"""The web twin view: `roadtwin service dashboard` (docs/dashboard.md)."""
