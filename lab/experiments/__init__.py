"""The paper's experiments: each runs its grid and writes its report (data + template)."""
