"""Safety monitor: pivot (trocar) error, organ distance, limits and watchdogs; pure checks with time passed in."""
