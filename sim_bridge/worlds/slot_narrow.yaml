# Thesis chapter 4.6: two solid blocks 1.5 m long (along y) and 0.3 m deep, front faces
# at x = 1.0, separated by a 0.04 m gap: less than the guard radius (0.085 m).
name: slot_narrow
start: [0.0, 0.0, 0.0]
obstacles:
  - name: block1
    polygon: [[1.0, -1.0], [1.3, -1.0], [1.3, 0.5], [1.0, 0.5]]
  - name: block2
    polygon: [[1.0, 0.54], [1.3, 0.54], [1.3, 2.04], [1.0, 2.04]]
