"""The REST + WebSocket API and the web page, over the appliance's services. No OpenCV, serial or numpy here."""
