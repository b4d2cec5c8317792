# The paper's method (Goo et al.): greedy tag chaining, the first tag seen at the origin, each
# new tag placed once from the last known tag in view, the robot read off that tag.
backend:
  name: chain
