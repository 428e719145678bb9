# Sourced by the LiRE-style drivers, as their first step that changes anything: nice acts only within an autogroup (a
# session), so lower the session's weight too, where the session is the driver's own (started with setsid), never
# that of the terminal or test runner that ran it (the change would outlast the driver). Not for an interactive
# shell: a login shell leads its session, so this would lower the terminal itself.
#   . benchmarks/checks/yield.sh [NICE]    # the session's autogroup nice value, default 19
# The collections take 10 and the grid 19 (weights 110 and 15 against a terminal's 1024): the terminal's work comes
# first, then the collections (each one sequential run of hours), and the grid takes the cores they leave.
if [[ $(awk '{print $6}' /proc/$$/stat 2>/dev/null) == "$$" ]]; then
    echo "${1:-19}" > /proc/self/autogroup 2>/dev/null || true
fi
