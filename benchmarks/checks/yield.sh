# Sourced by the LiRE-style drivers, as their first step that changes anything: nice acts only within an autogroup (a
# session), so lower the session's weight too, where the session is the driver's own (started with setsid), never
# that of the terminal or test runner that ran it (the change would outlast the driver). Not for an interactive
# shell: a login shell leads its session, so this would lower the terminal itself.
if [[ $(awk '{print $6}' /proc/$$/stat 2>/dev/null) == "$$" ]]; then
    echo 19 > /proc/self/autogroup 2>/dev/null || true
fi
