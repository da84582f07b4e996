# Thesis chapter 4.6: two solid blocks 1.5 m long (along y) and 0.3 m deep, front faces
# at x = 1.0, separated by a 0.60 m gap: wider than the drone (0.43 m).
name: slot_wide
start: [0.0, 0.0, 0.0]
obstacles:
  - name: block1
    polygon: [[1.0, -1.0], [1.3, -1.0], [1.3, 0.5], [1.0, 0.5]]
  - name: block2
    polygon: [[1.0, 1.1], [1.3, 1.1], [1.3, 2.6], [1.0, 2.6]]
