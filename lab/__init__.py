"""emqa lab: training and evaluation of the models (`emqa train`, `emqa eval`, `emqa calibrate`,
`emqa ceilings`). The CLI's commands import it; the HTTP service and `models` never do."""
