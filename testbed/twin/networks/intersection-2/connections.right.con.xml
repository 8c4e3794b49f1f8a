<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #2 lane use, right-hand traffic (lane 0, the sidewalk, and lane 1 lie
     on the right, at the kerb). Main approaches: kerbside lane 1 straight + right (the
     near-side turn), inner lane 2 straight + left (the far-side turn). Minor approaches:
     lane 1 straight + right, lane 2 left only. No U-turns. Unsignalised: crossings
     on all four arms where pedestrians wait for a gap (no priority; see the left file). -->
<connections>
    <connection from="W2C" to="C2E" fromLane="1" toLane="1"/>
    <connection from="W2C" to="C2E" fromLane="2" toLane="2"/>
    <connection from="W2C" to="C2S" fromLane="1" toLane="1"/>
    <connection from="W2C" to="C2N" fromLane="2" toLane="1"/>

    <connection from="E2C" to="C2W" fromLane="1" toLane="1"/>
    <connection from="E2C" to="C2W" fromLane="2" toLane="2"/>
    <connection from="E2C" to="C2N" fromLane="1" toLane="1"/>
    <connection from="E2C" to="C2S" fromLane="2" toLane="1"/>

    <connection from="N2C" to="C2S" fromLane="1" toLane="1"/>
    <connection from="N2C" to="C2W" fromLane="1" toLane="1"/>
    <connection from="N2C" to="C2E" fromLane="2" toLane="2"/>

    <connection from="S2C" to="C2N" fromLane="1" toLane="1"/>
    <connection from="S2C" to="C2E" fromLane="1" toLane="1"/>
    <connection from="S2C" to="C2W" fromLane="2" toLane="2"/>

    <crossing node="C" edges="N2C C2N" width="4.0"/>
    <crossing node="C" edges="E2C C2E" width="4.0"/>
    <crossing node="C" edges="S2C C2S" width="4.0"/>
    <crossing node="C" edges="W2C C2W" width="4.0"/>
</connections>
