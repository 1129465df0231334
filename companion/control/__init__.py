"""Flight control: the geometric controller on SE(3) and the flat-output reference it tracks."""
