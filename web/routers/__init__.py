"""One router per resource of the REST API; each handler calls one service of `appliance.compose.Appliance`."""
