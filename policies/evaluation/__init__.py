"""The paper's evaluation protocol: episodes, results, and their reports."""
