"""The live view of a run (``ldt run --view``): what the bus tap decodes, drawn for Foxglove.

``mapgeo`` reads an intersection's lanes from its SUMO network; ``live_tables`` follows the
measurement tables the nodes write while the run goes (the CAVs' received CP and fused objects);
``foxglove_view`` is the tap sink (``testbed.nodes.tap.TapSink``) that serves all of it on a
Foxglove WebSocket. The view only reads: the tap hands it records, the run folder its tables.

Layer: above ``testbed.nodes`` (it reads the tap's records and the plan), below the CLI; nodes
name it only as a string in ``testbed.nodes.tap.SINK_FACTORIES``, the tap process imports it.
"""
