"""What a flight leaves behind: Rerun recordings at the control rate, recordings as tables
(`mars export`, `mars view`), and Matplotlib drawings of assemblies.

May import `model`, `wire`, `mission` and `magnets`.
"""
