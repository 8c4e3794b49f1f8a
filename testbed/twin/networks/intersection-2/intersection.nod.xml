<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #2: a larger, busier, skewed four-arm junction, unsignalised as
     the paper's RSU sites: the main road (W-E) has priority, the minor road (N-S)
     yields (junction type priority: give-way, no stop). The main road runs
     W (195 deg) - E (20 deg), bending by 5 deg at the junction; the minor road
     N (125 deg) - S (305 deg) crosses it at 105/75 deg (angles counter-clockwise from east). The junction centre C is
     the network origin (offset normalisation is off). -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="priority"/>
    <node id="E" x="122.16" y="44.46" type="dead_end"/>
    <node id="N" x="-74.57" y="106.49" type="dead_end"/>
    <node id="W" x="-125.57" y="-33.65" type="dead_end"/>
    <node id="S" x="74.57" y="-106.49" type="dead_end"/>
</nodes>
