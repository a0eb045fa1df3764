"""Session reports: metrics (pure), figures (matplotlib) and the HTML report."""
