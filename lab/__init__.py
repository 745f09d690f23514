"""emqa lab: training and evaluation of the models (`emqa train`, `emqa eval`,
`emqa calibrate`, `emqa ceilings`); the service never imports it."""
