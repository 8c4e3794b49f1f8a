<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #2 lane use. Main approaches: right lane straight + right,
     left lane straight + left. Minor approaches: right lane straight + right,
     left lane left only. No U-turns. Signalised crossings on all four arms. -->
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
