# Thesis chapter 4.4: thin acrylic panels - a 1.22 m wall, a right-angled concave corner,
# a 1.0 m wall, a 120 deg corner bending away from the drone, a 1.0 m wall.
name: corners
start: [0.0, 0.0, 0.0]
obstacles:
  - name: panels
    wall: [[1.0, -0.22], [1.0, 1.0], [0.0, 1.0], [-0.5, 1.866]]
    thickness: 0.01
