"""Capture nodes on several hosts and one fusion centre, over Zenoh (docs/deployment.md, docs/cluster-messages.md).

`wire` (the versioned messages), `session` (a Zenoh session from `[cluster]`), `node` (`mvcap node`: the
cameras and detection of one host, published), `centre` (`ClusterCapture`: the `Capture` of `mvcap run` with
`[cluster]`, assembling the nodes' frames by trigger sequence), `local` (`LocalCluster`: one host's capture-node
processes on the same node and centre code, `capture.transport = "zenoh"`)."""
