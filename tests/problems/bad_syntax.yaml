# A bad file for golden error tests: broken YAML (unclosed flow sequence).
states: [x, y
controls: [u]
