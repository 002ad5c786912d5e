"""The application layer: the measured chute run with run files and resume
(`chute_run`), the `jaxdem` command (`cli`), plots (`plot`)."""
