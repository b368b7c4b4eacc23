"""Leader process: runs APC and balanced allocation at 500 Hz and commands every follower.

Unfinished: the process arrives with the leader/follower issue; today this package only reserves
its place in the layout.
"""
