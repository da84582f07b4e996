# Free flight: no obstacles (false-contact check).
name: empty
start: [0.0, 0.0, 0.0]
obstacles: []
