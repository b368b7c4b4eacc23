"""The names a flight's control parts are chosen by (command lines, run specifications),
apart from the parts themselves so that a command's parser can offer them without loading the
controller."""

CONTROLLERS = ("apc", "pid")
ALLOCATIONS = ("balanced", "rule")
STATE_SOURCES = ("estimate", "truth")  # motion capture through the estimator | the truth
