<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #1: unsignalised four-way crossing in front of a school.
     East-west is the priority road, north-south traffic has stop signs.
     Coordinates are kept as written (offset normalisation is off): the
     junction centre C is the network origin. -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="priority_stop"/>
    <node id="N" x="0.0" y="70.0" type="dead_end"/>
    <node id="E" x="70.0" y="0.0" type="dead_end"/>
    <node id="S" x="0.0" y="-70.0" type="dead_end"/>
    <node id="W" x="-70.0" y="0.0" type="dead_end"/>
</nodes>
