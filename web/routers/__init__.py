"""One router per resource of the REST API; each handler calls `appliance.services.Services`."""
