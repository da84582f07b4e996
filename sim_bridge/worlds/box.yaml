# Thesis chapter 4.5: a 1.22 x 1.0 m box traced all the way round from outside.
name: box
start: [0.0, 0.0, 0.0]
obstacles:
  - name: box
    polygon: [[1.0, -0.5], [2.22, -0.5], [2.22, 0.5], [1.0, 0.5]]
